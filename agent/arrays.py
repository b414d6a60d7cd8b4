"""The learner's arithmetic in numpy: a torch MLP's layers as arrays that share its parameters'
memory, their forward and backward passes, and Adam on them.

For networks this small (3 x 64 units, batches of 128) an update is mostly per-operation overhead,
which torch's autograd and optimisers have more of than numpy: the same DDPG update costs 1.6 ms
here against 2.6-2.9 ms in torch (2026-12-17, one BLAS thread; see mimir/__init__.py). The torch
modules stay what a policy is saved, loaded, averaged and run from; training writes their weights
in place.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

# torch.optim.Adam's defaults
BETAS = (0.9, 0.999)
EPS = 1e-8


class Layers:
    """The linear layers of an MLP (ReLUs between them) as numpy views of its parameters, all in one
    flat buffer (`values`, with `grads` laid out alike), so that one optimiser step is a few array
    operations. The module's parameters become views of that buffer: loading a state into the module
    reaches the arrays, and updating the arrays changes the module."""

    def __init__(self, net: nn.Module):
        linears = [module for module in net if isinstance(module, nn.Linear)]
        parameters = [p for linear in linears for p in (linear.weight, linear.bias)]
        flat = torch.cat([p.detach().reshape(-1) for p in parameters])
        self.values = flat.numpy()
        self.grads = np.zeros_like(self.values)
        self.weights, self.biases, self.weight_grads, self.bias_grads = [], [], [], []
        at = 0
        for linear in linears:
            for p, values, grads in ((linear.weight, self.weights, self.weight_grads),
                                     (linear.bias, self.biases, self.bias_grads)):
                size = p.numel()
                p.data = flat[at:at + size].view_as(p)
                values.append(self.values[at:at + size].reshape(p.shape))
                grads.append(self.grads[at:at + size].reshape(p.shape))
                at += size

    def forward(self, x: np.ndarray) -> list[np.ndarray]:
        """The input and every layer's output (after its ReLU), the last being the network's."""
        seen = [x]
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            x = x @ weight.T
            x += bias
            if i < last:
                np.maximum(x, 0.0, out=x)
            seen.append(x)
        return seen

    def backward(self, seen: list[np.ndarray], grad: np.ndarray, weights: bool = True,
                 inputs: bool = False) -> np.ndarray | None:
        """Back from the gradient at the output of the pass `seen`: with `weights`, the weights'
        gradients are written into `grads`; with `inputs`, the gradient at the input is returned."""
        last = len(self.weights) - 1
        for i in range(last, -1, -1):
            if i < last:
                grad = grad * (seen[i + 1] > 0.0)
            if weights:
                np.matmul(grad.T, seen[i], out=self.weight_grads[i])
                grad.sum(axis=0, out=self.bias_grads[i])
            if i or inputs:
                grad = grad @ self.weights[i]
        return grad if inputs else None

    def follow(self, source: "Layers", polyak: float) -> None:
        """Move these weights toward `source`'s: w <- polyak w + (1 - polyak) w_source."""
        self.values *= polyak
        self.values += (1.0 - polyak) * source.values


class Adam:
    """torch.optim.Adam's arithmetic (its default betas and eps, no weight decay) on the flat buffer
    of one Layers."""

    def __init__(self, layers: Layers, lr: float):
        self.layers, self.lr = layers, lr
        self.mean = np.zeros_like(layers.values)
        self.mean_sq = np.zeros_like(layers.values)
        self.steps = 0

    def step(self) -> None:
        grads = self.layers.grads
        self.steps += 1
        self.mean *= BETAS[0]
        self.mean += (1.0 - BETAS[0]) * grads
        self.mean_sq *= BETAS[1]
        self.mean_sq += (1.0 - BETAS[1]) * grads * grads
        denominator = np.sqrt(self.mean_sq)
        denominator /= math.sqrt(1.0 - BETAS[1] ** self.steps)
        denominator += EPS
        self.layers.values -= (self.lr / (1.0 - BETAS[0] ** self.steps)) * self.mean / denominator

    def state(self) -> dict[str, torch.Tensor]:
        return {"mean": torch.from_numpy(self.mean.copy()), "mean_sq": torch.from_numpy(self.mean_sq.copy()),
                "steps": torch.tensor(self.steps)}

    def load(self, state: dict[str, torch.Tensor]) -> None:
        self.mean[:] = state["mean"].numpy()
        self.mean_sq[:] = state["mean_sq"].numpy()
        self.steps = int(state["steps"])
