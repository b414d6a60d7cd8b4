import json

import numpy as np
import pytest

from mimir.bench.safety import Stream, run_episode, streams
from mimir.cli import main
from models import ArmState, Command, CommandSource, omx
from safety import SafetyFilter
from safety.reference import ReferenceMPC


def test_the_adversarial_suite_collides_raw_and_not_filtered():
    into_floor = next(s for s in streams() if s.name == "into_floor")
    short = Stream(into_floor.name, into_floor.make, steps=60)
    raw = run_episode(short, filtered=False, seed=0)
    safe = run_episode(short, filtered=True, seed=0)
    assert raw["collision_steps"] > 0
    assert safe["collision_steps"] == 0 and safe["limit_violations"] == 0
    assert len(safe["latency"]) == 60 and not raw["latency"]


@pytest.mark.parametrize("name", ["into_floor", "into_lever_housing", "joint3_limit_high"])
def test_on_an_arm_that_lags_two_steps_behind_soft_servos_the_filter_still_keeps_it_clear(name):
    from mimir.bench.safety import LAGGING_RIG

    stream = next(s for s in streams() if s.name == name)
    short = Stream(stream.name, stream.make, steps=80)
    raw = run_episode(short, filtered=False, seed=1, rig=LAGGING_RIG)
    safe = run_episode(short, filtered=True, seed=1, rig=LAGGING_RIG)
    assert raw["collision_steps"] + raw["limit_violations"] > 0
    assert safe["collision_steps"] == 0 and safe["limit_violations"] == 0


def test_bench_safety_writes_the_documented_json(tmp_path, capsys, monkeypatch):
    import mimir.bench.safety as bench

    monkeypatch.setattr(bench, "ADVERSARIAL_STEPS", 8)
    few = [s for s in bench.streams() if s.name in ("random_full_speed", "joint2_limit_high")]
    monkeypatch.setattr(bench, "streams", lambda policy=None: few)
    path, png = tmp_path / "safety.json", tmp_path / "safety.png"
    assert main(["bench", "safety", "--episodes", "1", "--reference-samples", "0", "--json", str(path),
                 "--png", str(png), "--solver", "osqp"]) == 0
    figures = json.loads(path.read_text())
    assert figures["solver"] == "osqp"
    assert set(figures["scenarios"]) == {"random_full_speed", "joint2_limit_high"}
    for modes in figures["scenarios"].values():
        for metrics in modes.values():
            for key in ("success_rate", "collision_episodes", "collision_steps_per_episode", "min_clearance_m",
                        "limit_violations", "interventions", "mean_intervention", "max_intervention",
                        "backup_used", "infeasible", "episodes"):
                assert key in metrics
    assert {"p50", "p99", "max"} <= set(figures["latency_ms"])
    per_scenario = [modes["filtered"]["latency_ms"]["max"] for modes in figures["scenarios"].values()]
    assert max(per_scenario) == pytest.approx(figures["latency_ms"]["max"])
    slowest = figures["slowest_calls"]
    assert len(slowest) == 10 and [c["ms"] for c in slowest] == sorted((c["ms"] for c in slowest), reverse=True)
    assert slowest[0]["ms"] == pytest.approx(figures["latency_ms"]["max"])
    assert {c["scenario"] for c in slowest} <= set(figures["scenarios"]) and all(0 <= c["step"] < 8 for c in slowest)
    assert png.stat().st_size > 10_000
    assert figures["env_step_ms"] > 0  # the bare env's step, timed in the same run
    assert figures["latency_over_env_step"]["p99"] == pytest.approx(figures["latency_ms"]["p99"] / figures["env_step_ms"])
    out = capsys.readouterr().out
    assert "filter latency" in out and "one LeverPull env step" in out


def test_bench_safety_refuses_an_unknown_solver_before_running(capsys):
    assert main(["bench", "safety", "--episodes", "1", "--reference-samples", "0", "--solver", "cplex"]) == 2
    assert "daqp, osqp" in capsys.readouterr().err


@pytest.mark.parametrize("movable", [(True, True, True, True), (False, True, True, True)])
def test_the_nonlinear_reference_agrees_with_the_qp_in_free_space(movable):
    guard = SafetyFilter(lever_base_x=0.25, movable=movable)
    state = ArmState(q=omx.HOME, dq=np.zeros(4), gripper=0.019, timestamp=0.0)
    command = Command(dq=np.array([0.0, 0.3, 0.0, 0.0]), gripper=0.019, source=CommandSource.AGENT, duration=0.05)
    gap = ReferenceMPC(guard).compare(state, command)  # accelerating too hard: both must deviate alike
    assert gap.nlp_status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert gap.first_step_difference < 1e-3
    assert abs(gap.qp_cost - gap.nlp_cost) < 1e-3 and gap.nlp_worst_true_violation < 1e-6


def test_a_policy_adds_its_scenarios_on_measured_and_estimated_input(untrained_policy):
    from mimir.bench.safety import streams

    assert not [s for s in streams() if s.name.startswith("policy")]
    found = {s.name: s for s in streams(untrained_policy("p", {}))}
    assert found["policy_measured"].env_options == {}
    assert found["policy_estimated"].env_options == {"lever_source": "estimated"}
    record = run_episode(Stream("short", found["policy_estimated"].make, steps=5,
                                env_options={"lever_source": "estimated"}), True, seed=0)
    assert len(record["latency"]) == 5
