"""Episodes: the environment by id, an agent's exploring actions, one episode of an env, and
rollout workers: processes of this machine that each run whole episodes with the cycle's policy.

Workers run whole episodes rather than stepping in lockstep with the learner: on this machine kind
a process that waits between steps finds its core cold, and an env step in a worker of gymnasium's
AsyncVectorEnv cost twice what it costs in a loop (2.4 against 1.2 ms; sleeping 1 ms before each
step does the same in one process).
"""

from __future__ import annotations

import importlib
import multiprocessing
import multiprocessing.connection
import os
import pickle
import traceback
from concurrent.futures import ProcessPoolExecutor
from typing import Callable

import gymnasium as gym
import numpy as np
import torch

from agent.her import DDPG
from agent.policy import Policy
from models.errors import InvalidValue

# how much lower a rollout worker's scheduling priority is than the learner's: with two workers and
# the learner on two cores, the learner's updates keep a core of their own and the workers share what
# is left (an epoch of the recipe: 45 s at equal priority, 35 s so, 2026-12-17)
WORKER_NICENESS = 10

# an info value kept with the episode (as the buffer's per-step numbers); others (lists, arrays) are not
NUMBER = (bool, int, float, np.number, np.bool_)


def import_env_module(module: str | None) -> None:
    """Import the module that registers the environment (e.g. `sim` for mimir/LeverPull-v0)."""
    if module:
        try:
            importlib.import_module(module)
        except ImportError as error:
            raise InvalidValue(f"cannot import the environment module {module!r} ({error})") from None


def in_processes(function: Callable, jobs: list[tuple]) -> list:
    """function(*job) for each job, each in a process of its own (here when there is one job)."""
    if len(jobs) == 1:
        return [function(*jobs[0])]
    # fork: the workers inherit the imported env module, as the rollout workers do
    with ProcessPoolExecutor(len(jobs), mp_context=multiprocessing.get_context("fork")) as pool:
        return list(pool.map(function, *zip(*jobs)))


def make_env(env_id: str, env_kwargs: dict):
    """The environment `env_id`, registered by a module imported before (an id naming a module of
    its own, gymnasium's "module:Name-v0", is refused: it would import whatever it names)."""
    if ":" in env_id:
        raise InvalidValue(f"environment id {env_id!r} names a module; give the id alone and the module that "
                           f"registers it with --env-module")
    steps = env_kwargs.get("max_episode_steps")
    if steps is not None and not (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1):
        raise InvalidValue(f"max_episode_steps must be a whole number >= 1, got {steps!r}")
    try:
        return gym.make(env_id, **env_kwargs)
    except gym.error.Error as error:
        raise InvalidValue(f"cannot make environment {env_id!r} ({error}); give the module that registers it "
                         f"with --env-module") from None


def explore(agent: DDPG | Policy, rng: np.random.Generator, noise: float = 0.0, random_eps: float = 0.0):
    """The agent's (or a policy's) actions for a batch of observations, with Gaussian noise and
    random actions; a policy that samples (TQC's) explores by its samples instead of the noise."""
    samples = isinstance(agent, Policy) and agent.sampling is not None
    added = 0.0 if samples else noise

    def act(obs: dict) -> np.ndarray:
        if samples:
            action = agent.sample(obs, rng)
        elif isinstance(agent, Policy):
            action = np.asarray(agent.act(obs), dtype=np.float64)
        else:
            action = agent.act(obs["observation"], obs["desired_goal"])
        if added or random_eps:
            action = np.clip(action + added * rng.standard_normal(action.shape), -1.0, 1.0)
            random = rng.random(len(action)) < random_eps
            action[random] = rng.uniform(-1.0, 1.0, (random.sum(), action.shape[1]))
        return action
    return act


def rollout(env, act: Callable[[dict], np.ndarray], seed: int | None = None,
            start: Callable[[dict], None] | None = None, on_step: Callable[[dict], None] | None = None) -> dict:
    """One episode of the env, actions from `act(observations)` given as a batch of one (`start`
    sees the first observations, `on_step` each step's info); arrays shaped (1, steps, ...), as the
    buffer stores a batch of episodes. The env is stepped directly: gymnasium's vector env of one
    copied every observation and info, a tenth of a filtered LeverPull step (docs/results.md)."""
    space = env.observation_space
    batch = lambda obs: {key: np.asarray(value, dtype=space[key].dtype)[None] for key, value in obs.items()}  # noqa: E731
    obs = batch(env.reset(seed=seed)[0])
    if start:
        start(obs)
    observations, achieved, goals, actions, infos = [obs["observation"]], [obs["achieved_goal"]], [], [], []
    while True:
        action = np.asarray(act(obs), dtype=np.float64)
        goals.append(obs["desired_goal"])
        step_obs, _, terminated, truncated, info = env.step(action[0].astype(np.float32))
        if on_step:
            on_step(info)
        obs = batch(step_obs)
        observations.append(obs["observation"])
        achieved.append(obs["achieved_goal"])
        actions.append(action)
        infos.append({key: float(value) for key, value in info.items() if isinstance(value, NUMBER)})
        if terminated or truncated:
            break
    keys = set.intersection(*(set(i) for i in infos))
    stack = lambda xs: np.stack(xs, axis=1)  # noqa: E731
    return {"obs": stack(observations), "achieved": stack(achieved), "goal": stack(goals), "action": stack(actions),
            "info": {k: np.array([[i[k] for i in infos]]) for k in sorted(keys)},
            "success": np.array([float(info.get("is_success", 0.0))])}


def run_episodes(env, policy: Policy, count: int, noise: float, random_eps: float, seed: int) -> list[dict]:
    """`count` episodes of `policy` in `env`, exploring with `noise` and `random_eps`, all drawn from `seed`."""
    rng = np.random.default_rng(seed)
    act = explore(policy, rng, noise, random_eps)
    return [rollout(env, act, seed=int(rng.integers(2 ** 31))) for _ in range(count)]


class ProcessRollouts:
    """`workers` processes of this machine, each with its own environment: a cycle's episodes are
    shared out among them (in the workers' order), each run with the policy as the learner has it
    then. `episodes` waits for them, so the learner updates while no rollout runs, as when it runs the
    episodes itself; `send` then `receive` lets it update meanwhile."""

    def __init__(self, env_id: str, env_kwargs: dict, env_module: str | None, workers: int):
        if workers < 1:
            raise InvalidValue(f"rollout workers must be at least 1, got {workers}")
        context = multiprocessing.get_context("fork")  # the workers inherit the imported env module
        self._connections, self._processes = [], []
        for _ in range(workers):
            mine, theirs = context.Pipe()
            process = context.Process(target=_serve, args=(theirs, env_id, env_kwargs, env_module), daemon=True)
            process.start()
            theirs.close()
            self._connections.append(mine)
            self._processes.append(process)
        try:
            for connection in self._connections:  # every env made (or its error raised) before the first cycle
                _answer(connection)
        except Exception:
            self.close()
            raise

    def episodes(self, policy: Policy, count: int, noise: float, random_eps: float,
                 rng: np.random.Generator) -> list[dict]:
        self.send(policy, count, noise, random_eps, rng)
        return self.receive()

    def send(self, policy: Policy, count: int, noise: float, random_eps: float, rng: np.random.Generator) -> None:
        """Start `count` episodes on the workers; `receive` returns them (the learner may work meanwhile)."""
        for connection, job in zip(self._connections, self._jobs(policy, count, noise, random_eps, rng)):
            connection.send_bytes(job)

    def receive(self) -> list[dict]:
        return [episode for connection in self._connections for episode in _answer(connection)]

    def exchange(self, policy: Policy, count: int, noise: float, random_eps: float,
                 rng: np.random.Generator) -> list[dict]:
        """`receive`, starting each worker on its share of the next `count` episodes (as `send`) the
        moment it has answered, not once all have: a worker done first does not wait for the others."""
        jobs = self._jobs(policy, count, noise, random_eps, rng)
        waiting = {connection: worker for worker, connection in enumerate(self._connections)}
        answers = {}
        while waiting:
            for connection in multiprocessing.connection.wait(list(waiting)):
                worker = waiting.pop(connection)
                answers[worker] = _answer(connection)
                connection.send_bytes(jobs[worker])
        return [episode for worker in sorted(answers) for episode in answers[worker]]

    def _jobs(self, policy: Policy, count: int, noise: float, random_eps: float,
              rng: np.random.Generator) -> list[bytes]:
        """Each worker's job: its share of the episodes (in the workers' order), the seed they are
        drawn from, pickled plainly (a connection's own pickling moves a policy's tensors to shared
        memory: 7.5 ms a policy sent and loaded, against 1.3 ms so, 2026-12-18)."""
        workers = len(self._connections)
        shares = [count // workers + (i < count % workers) for i in range(workers)]
        return [pickle.dumps((policy, share, noise, random_eps, int(rng.integers(2 ** 31)))) for share in shares]

    def close(self) -> None:
        for connection in self._connections:
            try:
                connection.send_bytes(pickle.dumps(None))
            except OSError:  # that worker has gone already (it could not make its env)
                pass
            connection.close()
        for process in self._processes:
            process.join(timeout=10)
            if process.is_alive():
                process.kill()
        self._connections, self._processes = [], []


def _serve(connection, env_id: str, env_kwargs: dict, env_module: str | None) -> None:
    """A worker: make the env, then run each batch of episodes asked for until told to stop (None);
    an error goes back to the learner, which raises it."""
    torch.set_num_threads(1)
    os.nice(WORKER_NICENESS)
    try:
        import_env_module(env_module)
        env = make_env(env_id, env_kwargs)
    except Exception as error:  # noqa: BLE001 - raised again in the learner, with its own type
        connection.send(("error", (error, traceback.format_exc())))
        return
    connection.send(("ready", None))
    try:
        while (job := pickle.loads(connection.recv_bytes())) is not None:
            try:
                connection.send(("episodes", run_episodes(env, *job)))
            except Exception as error:  # noqa: BLE001 - as above
                connection.send(("error", (error, traceback.format_exc())))
    finally:
        env.close()


def _answer(connection):
    """A worker's answer; its error raised here, with the worker's traceback as a note."""
    kind, value = connection.recv()
    if kind == "error":
        error, where = value
        error.add_note(f"in a rollout worker:\n{where}")
        raise error
    return value
