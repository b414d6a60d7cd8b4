"""The learners' arithmetic, compiled with numba: a torch MLP's layers as arrays that share its
parameters' memory, and DDPG's and TQC's whole updates on them: every network's forward and backward
passes in one compiled call, then one Adam step a network.

For networks this small (3 x 64 units, batches of 128) an update is mostly per-operation overhead:
the same DDPG update cost 2.6-2.9 ms in torch, 1.6 ms as numpy calls, and compiled it leaves little
but the matrix products (docs/results.md). The torch modules stay what a policy is saved, loaded,
averaged and run from; training writes their weights in place. Compiled on first use and cached
beside this file.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
from torch import nn

from agent.config import LOG_STD_RANGE
from models.compiled_cache import drop_unreadable

compiled = numba.njit(cache=True)

# torch.optim.Adam's defaults
BETAS = (0.9, 0.999)
EPS = 1e-8
TINY = 1e-30  # Adam's moments below this are 0 (see _adam)


class Layers:
    """The linear layers of an MLP (ReLUs between them) as numpy views of its parameters, all in one
    flat buffer (`values`, with `grads` laid out alike), so that one optimiser step is one pass over
    it. The module's parameters become views of that buffer: loading a state into the module reaches
    the arrays, and updating the arrays changes the module. `net` is what the compiled passes take:
    (weights, biases, weight gradients, bias gradients), each a tuple by layer."""

    def __init__(self, net: nn.Module):
        linears = [module for module in net if isinstance(module, nn.Linear)]
        parameters = [p for linear in linears for p in (linear.weight, linear.bias)]
        flat = torch.cat([p.detach().reshape(-1) for p in parameters])
        self.values = flat.numpy()
        self.grads = np.zeros_like(self.values)
        weights, biases, weight_grads, bias_grads = [], [], [], []
        at = 0
        for linear in linears:
            for p, values, grads in ((linear.weight, weights, weight_grads), (linear.bias, biases, bias_grads)):
                size = p.numel()
                p.data = flat[at:at + size].view_as(p)
                values.append(self.values[at:at + size].reshape(p.shape))
                grads.append(self.grads[at:at + size].reshape(p.shape))
                at += size
        self.net = (tuple(weights), tuple(biases), tuple(weight_grads), tuple(bias_grads))

    def follow(self, source: "Layers", polyak: float) -> None:
        """Move these weights toward `source`'s: w <- polyak w + (1 - polyak) w_source."""
        self.values *= polyak
        self.values += (1.0 - polyak) * source.values


class Adam:
    """torch.optim.Adam's state (its default betas and eps, no weight decay) for the flat buffer of
    one Layers (or anything with float32 `values` and `grads` alike)."""

    def __init__(self, layers: Layers, lr: float):
        self.layers, self.lr = layers, lr
        self.mean = np.zeros_like(layers.values)
        self.mean_sq = np.zeros_like(layers.values)
        self.steps = 0

    def next_step(self) -> tuple:
        """(values, grads, mean, mean_sq, step size, sqrt of the second moment's bias correction) of
        the next step, as `_adam` takes them."""
        self.steps += 1
        return (self.layers.values, self.layers.grads, self.mean, self.mean_sq,
                self.lr / (1.0 - BETAS[0] ** self.steps), math.sqrt(1.0 - BETAS[1] ** self.steps))

    def step(self) -> None:
        """One step on the gradients in the buffer's `grads`."""
        _adam(*self.next_step())

    def state(self) -> dict[str, torch.Tensor]:
        return {"mean": torch.from_numpy(self.mean.copy()), "mean_sq": torch.from_numpy(self.mean_sq.copy()),
                "steps": torch.tensor(self.steps)}

    def load(self, state: dict[str, torch.Tensor]) -> None:
        self.mean[:] = state["mean"].numpy()
        self.mean_sq[:] = state["mean_sq"].numpy()
        self.steps = int(state["steps"])


def ddpg_step(actor: Layers, critic: Layers, actor_target: Layers, critic_target: Layers, adams: tuple[Adam, Adam],
              batch: dict[str, np.ndarray], demos: int, clip_return: float, action_l2: float,
              bc_weight: float) -> tuple[float, float, float, float]:
    """DDPG's update on `batch` (float32 arrays x, x_next, action, return, discount; its last
    `demos` rows demonstrations): the critic's and the actor's gradients, both from the networks as
    they stand, then an Adam step of each (`adams`: the actor's, the critic's). (critic loss, actor
    loss, mean Q, share of demonstration actions the Q-filter kept)."""
    columns = [np.ascontiguousarray(batch[key], dtype=np.float32) for key in ("x", "x_next", "action", "return",
                                                                               "discount")]
    losses = _gradients(actor.net, critic.net, actor_target.net, critic_target.net, *columns, demos,
                        clip_return, action_l2, bc_weight)
    for adam in adams:
        adam.step()
    return losses


@compiled
def forward(net, x):
    """The input and every layer's output (after its ReLU), the last being the network's."""
    weights, biases = net[0], net[1]
    seen = [x]
    last = len(weights) - 1
    for i in range(len(weights)):
        out = np.dot(seen[-1], weights[i].T)
        bias = biases[i]
        for r in range(out.shape[0]):
            for c in range(out.shape[1]):
                value = out[r, c] + bias[c]
                out[r, c] = value if i == last or value > 0.0 else 0.0
        seen.append(out)
    return seen


@compiled
def outputs(weights, biases, obs, goal, obs_mean, obs_std, goal_mean, goal_std, clip_obs, clip_range):
    """An actor's outputs for rows of observations and goals: each clipped, normalised and clipped
    again (agent.her.Normalizer), then the actor's layers."""
    x = np.empty((obs.shape[0], obs.shape[1] + goal.shape[1]))
    for values, mean, std, first in ((obs, obs_mean, obs_std, 0), (goal, goal_mean, goal_std, obs.shape[1])):
        for r in range(values.shape[0]):
            for c in range(values.shape[1]):
                value = min(max(values[r, c], -clip_obs), clip_obs)
                x[r, first + c] = min(max((value - mean[c]) / std[c], -clip_range), clip_range)
    return forward((weights, biases), x)[-1]


@compiled
def act(weights, biases, obs, goal, obs_mean, obs_std, goal_mean, goal_std, clip_obs, clip_range):
    """A policy's actions (float32): the tanh of its actor's outputs."""
    raw = outputs(weights, biases, obs, goal, obs_mean, obs_std, goal_mean, goal_std, clip_obs, clip_range)
    return _tanh(raw).astype(np.float32)


@compiled
def _backward(net, seen, grad, write_weights, want_inputs):
    """Back from the gradient at the output of the pass `seen`: with `write_weights`, the weights'
    gradients are written into the net's; with `want_inputs`, the gradient at the input is returned."""
    weights, weight_grads, bias_grads = net[0], net[2], net[3]
    last = len(weights) - 1
    for i in range(last, -1, -1):
        if i < last:
            after = seen[i + 1]
            for r in range(grad.shape[0]):
                for c in range(grad.shape[1]):
                    if after[r, c] <= 0.0:
                        grad[r, c] = 0.0
        if write_weights:
            weight_grads[i][:, :] = np.dot(grad.T, seen[i])
            bias_grad = bias_grads[i]
            bias_grad[:] = 0.0
            for r in range(grad.shape[0]):
                for c in range(grad.shape[1]):
                    bias_grad[c] += grad[r, c]
        if i > 0 or want_inputs:
            grad = np.dot(grad, weights[i])
    return grad


@compiled
def _tanh(values):
    out = np.empty_like(values)
    for r in range(values.shape[0]):
        for c in range(values.shape[1]):
            out[r, c] = math.tanh(values[r, c])
    return out


@compiled
def _gradients(actor, critic, actor_target, critic_target, x, x_next, action, returns, discount, demos,
               clip_return, action_l2, bc_weight):
    """Both networks' gradients written: the critic's squared TD error to targets clipped to the
    return range (rewards are <= 0, so returns lie in [-1/(1-g), 0]), and the actor's loss through
    the critic's weights held fixed, with the Q-filtered imitation of the last `demos` rows."""
    rows, actions = action.shape
    next_action = _tanh(forward(actor_target, x_next)[-1])
    next_q = forward(critic_target, np.concatenate((x_next, next_action), axis=1))[-1]
    critic_seen = forward(critic, np.concatenate((x, action), axis=1))
    q = critic_seen[-1]
    error = np.empty_like(q)
    critic_loss = 0.0
    for r in range(rows):
        target = min(max(returns[r, 0] + discount[r, 0] * next_q[r, 0], -clip_return), 0.0)
        error[r, 0] = q[r, 0] - target
        critic_loss += error[r, 0] * error[r, 0]
    actor_seen = forward(actor, x)
    chosen = _tanh(actor_seen[-1])
    chosen_seen = forward(critic, np.concatenate((x, chosen), axis=1))
    q_chosen = chosen_seen[-1]
    _backward(critic, critic_seen, error * np.float32(2.0 / rows), True, False)
    toward = _backward(critic, chosen_seen, np.full_like(q_chosen, -1.0 / rows), False, True)
    toward = np.ascontiguousarray(toward[:, toward.shape[1] - actions:])
    scale = 2.0 * action_l2 / chosen.size
    actor_loss, kept = 0.0, 0.0
    for r in range(rows):
        actor_loss -= q_chosen[r, 0] / rows
        imitated = r >= rows - demos and q[r, 0] > q_chosen[r, 0]
        if imitated:
            kept += 1.0
        for a in range(actions):
            actor_loss += action_l2 * chosen[r, a] * chosen[r, a] / chosen.size
            toward[r, a] += scale * chosen[r, a]
            if imitated:
                gap = chosen[r, a] - action[r, a]
                actor_loss += bc_weight * gap * gap / demos
                toward[r, a] += 2.0 * bc_weight / demos * gap
            toward[r, a] *= 1.0 - chosen[r, a] * chosen[r, a]
    _backward(actor, actor_seen, toward, True, False)
    return critic_loss / rows, actor_loss, float(q.mean()), kept / demos if demos else 0.0


def tqc_step(actor: Layers, critics: list[Layers], critic_targets: list[Layers], adams: tuple[Adam, list[Adam]],
             batch: dict[str, np.ndarray], noise: np.ndarray, alpha: float, kept: int, kappa: float,
             update_actor: bool) -> tuple[float, float, float, float]:
    """TQC's update on `batch` (as ddpg_step's): the critics' quantile regression toward the target
    critics' lowest `kept` pooled atoms at the next state, and (with `update_actor`) the squashed
    Gaussian actor's gradient through the critics held fixed, both from the networks as they stand;
    then the Adam steps (`adams`: the actor's, the critics'). `noise`: (2, rows, actions) standard
    normal draws, the next actions' and the actor's. (critic loss, actor loss, mean Q, mean
    log-probability of the actor's actions; both NaN without the actor's update)."""
    columns = [np.ascontiguousarray(batch[key], dtype=np.float32) for key in ("x", "x_next", "action", "return",
                                                                               "discount")]
    losses = _tqc_gradients(actor.net, tuple(c.net for c in critics), tuple(t.net for t in critic_targets), *columns,
                            noise.astype(np.float32), np.float32(alpha), kept, np.float32(kappa), update_actor)
    actor_adam, critic_adams = adams
    for adam in critic_adams:
        adam.step()
    if update_actor:
        actor_adam.step()
    return losses


@compiled
def squash(outputs, noise, log_std_low, log_std_high):
    """Actions drawn through tanh from an actor's outputs (each action's mean, then its log std) with
    the standard normal `noise`: (actions, their log-probabilities, the std, whether each log std
    was clamped)."""
    rows, actions = noise.shape
    drawn = np.empty((rows, actions), dtype=np.float32)
    log_prob = np.zeros(rows, dtype=np.float32)
    std = np.empty((rows, actions), dtype=np.float32)
    clamped = np.zeros((rows, actions), dtype=np.bool_)
    half_log_2pi = 0.5 * math.log(2.0 * math.pi)
    for r in range(rows):
        for a in range(actions):
            log_std = outputs[r, actions + a]
            if log_std < log_std_low or log_std > log_std_high:
                clamped[r, a] = True
                log_std = min(max(log_std, log_std_low), log_std_high)
            std[r, a] = math.exp(log_std)
            raw = outputs[r, a] + std[r, a] * noise[r, a]
            drawn[r, a] = math.tanh(raw)
            # log N(raw) - log(1 - tanh(raw)^2), the latter as 2 (log 2 - raw - softplus(-2 raw))
            softplus = max(-2.0 * raw, 0.0) + math.log1p(math.exp(-abs(2.0 * raw)))
            log_prob[r] += (-0.5 * noise[r, a] ** 2 - log_std - half_log_2pi
                            - 2.0 * (math.log(2.0) - raw - softplus))
    return drawn, log_prob, std, clamped


@compiled
def tqc_target(actor, critic_targets, x_next, returns, discount, noise, alpha, kept):
    """TQC's target atoms (rows, kept): the target critics' atoms at the next state and an action the
    actor draws there (with `noise`), pooled, all but the lowest `kept` dropped, each a soft return."""
    low, high = LOG_STD_RANGE
    next_action, next_log_prob, _, _ = squash(forward(actor, x_next)[-1], noise, low, high)
    next_inputs = np.concatenate((x_next, next_action), axis=1)
    rows, members = len(x_next), len(critic_targets)
    quantiles = critic_targets[0][1][-1].shape[0]
    pooled = np.empty((rows, members * quantiles), dtype=np.float32)
    for m in range(members):
        pooled[:, m * quantiles:(m + 1) * quantiles] = forward(critic_targets[m], next_inputs)[-1]
    target = np.empty((rows, kept), dtype=np.float32)
    for r in range(rows):
        lowest = np.sort(pooled[r])[:kept]
        for j in range(kept):
            target[r, j] = returns[r, 0] + discount[r, 0] * (lowest[j] - alpha * next_log_prob[r])
    return target


@compiled
def _quantile_huber(q, target, kappa):
    """TQC's quantile Huber loss of the quantiles q (rows, n: quantile i at (i + 0.5) / n) against the
    target atoms (rows, kept, each row ascending), its mean over rows and atoms summed over the
    quantiles; and its gradient at q. Each atom's error u = atom - q is weighted |tau - [u < 0]| and
    is 0.5 u^2 within kappa, kappa (|u| - kappa / 2) beyond: with the atoms sorted, a quantile's sum
    over them splits into four runs (u < -kappa, -kappa <= u < 0, 0 <= u <= kappa, u > kappa), each
    summed from prefix sums, the runs' ends found by one sweep of the quantiles in ascending order."""
    rows, n = q.shape
    kept = target.shape[1]
    grad = np.empty_like(q)
    sums = np.zeros(kept + 1)
    squares = np.zeros(kept + 1)
    loss = 0.0
    for r in range(rows):
        atoms = target[r]
        for j in range(kept):
            sums[j + 1] = sums[j] + atoms[j]
            squares[j + 1] = squares[j] + atoms[j] * atoms[j]
        far_below = below = within = 0  # atoms below q - kappa, below q, at most q + kappa
        for i in np.argsort(q[r]):
            value, tau = float(q[r, i]), (i + 0.5) / n
            while far_below < kept and atoms[far_below] < value - kappa:
                far_below += 1
            while below < kept and atoms[below] < value:
                below += 1
            while within < kept and atoms[within] <= value + kappa:
                within += 1
            near_sum, near_squares = sums[below] - sums[far_below], squares[below] - squares[far_below]
            up_sum, up_squares = sums[within] - sums[below], squares[within] - squares[below]
            near_count, up_count, far_above = below - far_below, within - below, kept - within
            quadratic_near = near_squares - 2.0 * value * near_sum + near_count * value * value
            quadratic_up = up_squares - 2.0 * value * up_sum + up_count * value * value
            loss += ((1.0 - tau) * (kappa * (far_below * (value - 0.5 * kappa) - sums[far_below]) + 0.5 * quadratic_near)
                     + tau * (0.5 * quadratic_up
                              + kappa * (sums[kept] - sums[within] - far_above * (value + 0.5 * kappa))))
            grad[r, i] = ((1.0 - tau) * (kappa * far_below + near_count * value - near_sum)
                          - tau * (up_sum - up_count * value + kappa * far_above))
    scale = 1.0 / (rows * kept)
    grad *= np.float32(scale)
    return loss * scale, grad


@compiled
def _tqc_gradients(actor, critics, critic_targets, x, x_next, action, returns, discount, noise, alpha, kept, kappa,
                   update_actor):
    """The critics' gradients, and with `update_actor` the actor's, written (see tqc_step)."""
    rows, actions = action.shape
    members = len(critics)
    low, high = LOG_STD_RANGE
    quantiles = critics[0][1][-1].shape[0]
    target = tqc_target(actor, critic_targets, x_next, returns, discount, noise[0], alpha, kept)
    inputs = np.concatenate((x, action), axis=1)
    critic_loss, q_total = 0.0, 0.0
    for m in range(members):
        seen = forward(critics[m], inputs)
        q = seen[-1]
        q_total += q.sum()
        loss, grad = _quantile_huber(q, target, kappa)
        critic_loss += loss
        _backward(critics[m], seen, grad, True, False)
    mean_q = q_total / (rows * members * quantiles)
    if not update_actor:
        return critic_loss, np.nan, mean_q, np.nan
    actor_seen = forward(actor, x)
    drawn, log_prob, std, clamped = squash(actor_seen[-1], noise[1], low, high)
    drawn_inputs = np.concatenate((x, drawn), axis=1)
    toward = np.zeros((rows, actions), dtype=np.float32)  # d(actor loss)/d(action), the critics' part
    rated = 0.0
    share = np.float32(-1.0 / (rows * members * quantiles))
    for m in range(members):
        seen = forward(critics[m], drawn_inputs)
        rated += seen[-1].sum()
        into = _backward(critics[m], seen, np.full_like(seen[-1], share), False, True)
        toward += into[:, into.shape[1] - actions:]
    actor_loss = alpha * log_prob.mean() - rated / (rows * members * quantiles)
    grad = np.zeros((rows, 2 * actions), dtype=np.float32)
    entropy_share = alpha / rows
    for r in range(rows):
        for a in range(actions):
            # through raw = mean + std * noise; d log-prob / d raw = 2 tanh(raw), / d log std = -1 directly
            d_raw = toward[r, a] * (1.0 - drawn[r, a] ** 2) + entropy_share * 2.0 * drawn[r, a]
            grad[r, a] = d_raw
            if not clamped[r, a]:
                grad[r, actions + a] = d_raw * std[r, a] * noise[1, r, a] - entropy_share
    _backward(actor, actor_seen, grad, True, False)
    return critic_loss, actor_loss, mean_q, float(log_prob.mean())


@numba.njit(cache=True, fastmath=True)
def _adam(values, grads, mean, mean_sq, step_size, correction):
    """One step of torch.optim.Adam's arithmetic over a flat float32 buffer, its bias corrections
    given. In float32, so that the loop runs on vectors; moments below TINY are kept as 0: a weight
    whose gradient stays 0 (a dead unit) would otherwise decay them into float32's denormals, on
    which each operation is many times slower."""
    beta, beta_sq = np.float32(BETAS[0]), np.float32(BETAS[1])
    step_size, correction, eps = np.float32(step_size), np.float32(correction), np.float32(EPS)
    one, tiny, zero = np.float32(1.0), np.float32(TINY), np.float32(0.0)
    for i in range(values.size):
        grad = grads[i]
        first = beta * mean[i] + (one - beta) * grad
        second = beta_sq * mean_sq[i] + (one - beta_sq) * grad * grad
        first = first if abs(first) > tiny else zero
        second = second if second > tiny else zero
        mean[i], mean_sq[i] = first, second
        values[i] -= step_size * first / (np.sqrt(second) / correction + eps)


drop_unreadable(globals())  # a damaged cache of the functions above is compiled again, not a failure
