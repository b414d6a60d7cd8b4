"""What keeps the arm safe: the Drake model of arm and obstacles (model, distance: one plant per
process), the model-predictive safety filter that every command passes (filter, its compiled
arithmetic in kernels), its nonlinear reference for the benchmark, and a gymnasium wrapper that
filters an env's actions."""

from safety.filter import SafetyConfig, SafetyFilter, SafetyReport
from safety.model import Clearances, SafetyModel

__all__ = ["Clearances", "SafetyConfig", "SafetyFilter", "SafetyModel", "SafetyReport"]
