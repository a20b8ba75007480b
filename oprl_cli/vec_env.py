"""A synchronous vectorised env that carries reward VECTORS (Gymnasium's SyncVectorEnv cannot).

Autoreset happens in the same step: `obs` holds the first observation of the new episode and
`final_obs` the true last observation of the finished one, so learners bootstrap on truncation
from the real next state (SB3 issue #633) and no extra reset step is ever taken.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from oprl_cli import obs as obs_util


def _step_and_reset(env: gym.Env, action: Any) -> tuple[Any, Any, Any, bool, bool, int]:
    """One env's step with the same-step autoreset: (obs, final obs, reward, terminated, truncated, ticks);
    obs is the new episode's first where the step ended one, ticks the time steps the action took
    (`info["ticks"]`; 1 where the env does not say)."""
    o, r, term, trunc, info = env.step(action)
    final = o
    if term or trunc:
        o, _ = env.reset()
    return o, final, r, term, trunc, info.get("ticks", 1)


def _batch_of_one(obs: obs_util.Obs) -> obs_util.Obs:
    """A batch of one observation: a copy with a leading axis, as `obs_util.stack([obs])` makes."""
    return obs_util.tree_map(lambda value: np.array(value)[None], obs)


class StepBatch(NamedTuple):
    obs: obs_util.Obs
    """Next observations; the reset observation where an episode just ended."""
    rewards: np.ndarray
    """[n_envs, reward_dim] float32 reward vectors."""
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: obs_util.Obs
    """The true next observation of every env (the terminal one where an episode ended); from a worker
    process, (the envs that ended, their rows) only."""
    ticks: np.ndarray
    """[n_envs] float32: the time steps each env's action took (learners discount s' by gamma^ticks)."""


def stack_steps(batches: Sequence[StepBatch]) -> StepBatch:
    """Members' vector steps as one batch, every field [k, n_envs, ...] (`Learner.observe` takes them so)."""
    return StepBatch(*(obs_util.stack_members(field) for field in zip(*batches, strict=True)))


class SyncVecEnv:
    """Steps `n` envs in lock-step in this process."""

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]]):
        self.envs = [fn() for fn in env_fns]
        self.num_envs = len(self.envs)

    def live_workers(self) -> int:
        """Env worker processes alive (none: these envs step in this process)."""
        return 0

    def reset(self, seed: int) -> tuple[obs_util.Obs, list[dict[str, Any]]]:
        results = [env.reset(seed=seed + i) for i, env in enumerate(self.envs)]
        return obs_util.stack([o for o, _ in results]), [i for _, i in results]

    def step(self, actions: np.ndarray) -> StepBatch:
        if self.num_envs == 1:
            return self._step_one(actions[0])
        steps = [_step_and_reset(env, action) for env, action in zip(self.envs, actions, strict=True)]
        obs, final, rewards, terms, truncs, ticks = (list(field) for field in zip(*steps, strict=True))
        return StepBatch(
            obs_util.stack(obs),
            np.asarray(rewards, dtype=np.float32),
            np.asarray(terms, dtype=bool),
            np.asarray(truncs, dtype=bool),
            obs_util.stack(final),
            np.asarray(ticks, dtype=np.float32),
        )

    def _step_one(self, action: Any) -> StepBatch:
        """`step` of a single env, the same batch without the lists and stacks (a population steps one
        env per member: the general path's wrapping cost ~2x the delivery env's own step)."""
        o, final, r, term, trunc, ticks = _step_and_reset(self.envs[0], action)
        return StepBatch(
            _batch_of_one(o),
            np.array(r, dtype=np.float32)[None],
            np.array([term], dtype=bool),
            np.array([trunc], dtype=bool),
            _batch_of_one(final),
            np.array([ticks], dtype=np.float32),
        )

    def snapshot(self) -> bytes | None:
        """The envs pickled (their episodes and RNGs), or None when they cannot be (an engine process)."""
        try:
            return pickle.dumps(self.envs)
        except Exception:
            return None

    def restore(self, data: bytes) -> bool:
        for env in self.envs:
            env.close()
        self.envs = pickle.loads(data)
        return True

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _worker(remote, parent_remote, cfg, indices: list[int], cpu: int | None) -> None:
    """A worker process: pinned to `cpu` (engine processes it starts inherit the pin), steps its envs."""
    import torch

    parent_remote.close()
    # ARCHITECTURE.md, Measured facts: with env workers, two torch threads collapsed throughput
    torch.set_num_threads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the trainer handles it
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    from oprl_cli.registry import make_env

    venv = SyncVecEnv([lambda: make_env(cfg)] * len(indices))
    try:
        while True:
            command, data = remote.recv()
            if command == "reset":
                # the indices are contiguous: local env j is env indices[0] + j, seeded seed + that index
                remote.send(venv.reset(seed=data + indices[0]))
            elif command == "step":
                step = venv.step(data)
                # the true final observations differ from `obs` only where an episode ended: send those rows
                ended = np.flatnonzero(step.terminated | step.truncated)
                remote.send(step._replace(final_obs=(ended, obs_util.index(step.final_obs, ended))))
            elif command == "close":
                break
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        venv.close()
        remote.close()


class ProcVecEnv:
    """`n` envs split over `workers` processes, worker w pinned to core w (mod the usable cores) unless
    OPRL_PIN_ENV_WORKERS=0 (set by sweeps that run several children on one machine: they would all pin
    to the same first cores).

    Same interface and semantics as SyncVecEnv (same-step autoreset, `final_obs`); env i is seeded
    seed + i, whichever worker holds it, so results do not depend on the number of workers.
    """

    def __init__(self, cfg, n_envs: int, workers: int):
        ctx = mp.get_context("spawn")
        cores = sorted(os.sched_getaffinity(0))
        pin = os.environ.get("OPRL_PIN_ENV_WORKERS", "1") != "0"
        splits = [list(part) for part in np.array_split(np.arange(n_envs), workers)]
        self.num_envs = n_envs
        self.bounds = np.cumsum([0] + [len(s) for s in splits])
        self.remotes, self.procs = [], []
        for w, indices in enumerate(splits):
            remote, child = ctx.Pipe()
            proc = ctx.Process(
                target=_worker,
                args=(child, remote, cfg, [int(i) for i in indices], cores[w % len(cores)] if pin else None),
                daemon=True,
            )
            proc.start()
            child.close()
            self.remotes.append(remote)
            self.procs.append(proc)

    def live_workers(self) -> int:
        """Env worker processes of this vector env that are alive (`perf/env_workers`)."""
        return sum(proc.is_alive() for proc in self.procs)

    def reset(self, seed: int) -> tuple[Any, list[dict[str, Any]]]:
        for remote in self.remotes:
            remote.send(("reset", seed))
        parts = [remote.recv() for remote in self.remotes]
        return obs_util.concat([o for o, _ in parts]), [i for _, infos in parts for i in infos]

    def step(self, actions: np.ndarray) -> StepBatch:
        bounds = self.bounds
        for w, remote in enumerate(self.remotes):
            remote.send(("step", actions[bounds[w] : bounds[w + 1]]))
        parts = [remote.recv() for remote in self.remotes]
        obs = obs_util.concat([p.obs for p in parts])
        final = obs_util.tree_map(np.copy, obs)
        for start, p in zip(self.bounds, parts, strict=False):
            ended, rows = p.final_obs
            if len(ended):
                if isinstance(final, dict):
                    for key in final:
                        final[key][start + ended] = rows[key]
                else:
                    final[start + ended] = rows
        return StepBatch(
            obs,
            np.concatenate([p.rewards for p in parts]),
            np.concatenate([p.terminated for p in parts]),
            np.concatenate([p.truncated for p in parts]),
            final,
            np.concatenate([p.ticks for p in parts]),
        )

    def snapshot(self) -> None:
        """Envs in worker processes are not saved (a resume restarts their episodes)."""
        return None

    def restore(self, data: bytes) -> bool:
        return False

    def close(self) -> None:
        for remote in self.remotes:
            try:
                remote.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self.procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        for remote in self.remotes:
            remote.close()


def make_vec_env(cfg) -> SyncVecEnv | ProcVecEnv:
    """The vectorised env of a run: in this process, or over `cfg.env_workers` pinned worker processes."""
    if cfg.env_workers:
        return ProcVecEnv(cfg, cfg.n_envs, cfg.env_workers)
    from oprl_cli.registry import make_env

    return SyncVecEnv([lambda: make_env(cfg)] * cfg.n_envs)
