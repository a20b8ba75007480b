"""A synchronous vectorised env that carries reward VECTORS (Gymnasium's SyncVectorEnv cannot).

Autoreset happens in the same step: `obs` holds the first observation of the new episode and
`final_obs` the true last observation of the finished one, so learners bootstrap on truncation
from the real next state (SB3 issue #633) and no extra reset step is ever taken.
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection
import os
import pickle
import signal
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple, NoReturn

import gymnasium as gym
import numpy as np

from oprl_cli import obs as obs_util
from oprl_cli.stops import EnvWorkerDied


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


class _Failure(NamedTuple):
    """A worker's reply when its envs raised (one line: the trainer ends the run with it)."""

    message: str


def _no_fd_for_engines() -> None:
    """Every fd of this process past stderr becomes close-on-exec, so the engine processes its envs start
    (ViZDoom forks and execs one per env) inherit none: not the pipe to the trainer, whose end-of-file
    would otherwise never come, nor the write end of this worker's sentinel, which would otherwise never
    fire while an orphaned engine lives (issue 38: the trainer blocked for good on a dead worker)."""
    folder = "/proc/self/fd" if os.path.isdir("/proc/self/fd") else "/dev/fd"
    for name in os.listdir(folder):
        fd = int(name)
        if fd > 2:
            try:
                os.set_inheritable(fd, False)
            except OSError:  # the listing's own fd, closed by now
                pass


def _worker(remote, parent_remote, cfg, indices: list[int], cpu: int | None) -> None:
    """A worker process: pinned to `cpu` (engine processes it starts inherit the pin), steps its envs.

    It leads its own process group, which its engines join: the trainer kills what is left of that group
    when the worker is gone (`ProcVecEnv._reap`), and a signal to the trainer's group (Ctrl-C, `timeout`)
    reaches the trainer alone, which stops at a consistent step and closes its workers. A SIGTERM sent to
    the worker itself closes its envs (their engines with them) and ends it, after the reply in flight."""
    import torch

    parent_remote.close()
    os.setpgid(0, 0)
    _no_fd_for_engines()
    # ARCHITECTURE.md, Measured facts: with env workers, two torch threads collapsed throughput
    torch.set_num_threads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the trainer's to handle
    state = {"busy": False, "stop": False}

    def on_sigterm(signum: int, frame: Any) -> None:
        if state["busy"]:
            state["stop"] = True  # answer the command in hand first: the trainer is not left mid-step
        else:
            raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, on_sigterm)
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    from oprl_cli.registry import make_env

    venv: SyncVecEnv | None = None
    try:
        venv = SyncVecEnv([lambda: make_env(cfg)] * len(indices))
        while not state["stop"]:
            command, data = remote.recv()
            state["busy"] = True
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
            state["busy"] = False
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        pass  # the trainer is gone
    except Exception as exc:  # noqa: BLE001 -- an env failed (an engine died): the trainer ends the run
        first = (str(exc).strip().splitlines() or [""])[0].rstrip(".")
        try:
            remote.send(_Failure(f"{type(exc).__name__}: {first}" if first else type(exc).__name__))
        except OSError:
            pass
    finally:
        if venv is not None:
            try:
                venv.close()
            except Exception:  # noqa: BLE001 -- an env whose engine is already dead may fail to close
                pass
        remote.close()


# How long a worker whose engine ended has to report it (`_worker` does within milliseconds) before the
# trainer takes it for hung on that engine (`ProcVecEnv._recv`).
ENGINE_GRACE_S = 10.0


def _children(pid: int) -> list[int]:
    """The pids of the live child processes of `pid` (of any of its threads), from /proc; [] off Linux."""
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return []
    found: list[int] = []
    for task in tasks:
        try:
            found += [int(child) for child in Path(f"/proc/{pid}/task/{task}/children").read_text().split()]
        except OSError:  # the thread ended, or a kernel without the children files
            pass
    return found


def _pidfd(pid: int) -> int | None:
    """A descriptor that becomes readable when process `pid` ends (Linux >= 5.3), or None where there is none."""
    try:
        return os.pidfd_open(pid)
    except (AttributeError, OSError):  # not Linux, an old kernel, or the process is already gone
        return None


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
        # worker w's engines, pidfd -> pid, watched from its first reply on (None until then): `_recv`
        self.engines: list[dict[int, int] | None] = [None] * workers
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

    def _send(self, w: int, message: tuple[str, Any]) -> None:
        try:
            self.remotes[w].send(message)
        except OSError:  # a broken pipe: the worker is gone
            self._died(w)

    def _recv(self, w: int) -> Any:
        """Worker w's reply; never a wait on the pipe alone: its sentinel fires when it exits (its engines
        hold neither, `_no_fd_for_engines`), and a dead worker raises `EnvWorkerDied` (issue 38).

        Its engines are watched too. A worker whose engine died reports it (`_worker`), but not always: a
        ViZDoom engine killed while it holds the lock of its message queue (a process-shared mutex that no
        one can take again) leaves the worker blocked in the engine call for good. So once an engine has ended
        (its pidfd stays readable), a reply that does not come within ENGINE_GRACE_S means the worker is
        hung: it is killed and the run ends."""
        remote, sentinel = self.remotes[w], self.procs[w].sentinel
        engines = self.engines[w] or {}
        ready = mp.connection.wait([remote, sentinel, *engines])
        ended = [engines[fd] for fd in ready if fd in engines]
        if ended and remote not in ready and sentinel not in ready:
            ready = mp.connection.wait([remote, sentinel], timeout=ENGINE_GRACE_S)
            if not ready:
                self._reap(w)
                raise EnvWorkerDied(
                    f"env worker {w} (pid {self.procs[w].pid}): its engine process {ended[0]} ended and the "
                    f"worker gave no reply in {ENGINE_GRACE_S:g} s (killed)"
                )
        if remote in ready:  # a reply sent just before the worker exited is still read
            try:
                reply = remote.recv()
            except (EOFError, OSError):
                self._died(w)
            if isinstance(reply, _Failure):
                self._reap(w)
                raise EnvWorkerDied(f"env worker {w} (pid {self.procs[w].pid}): {reply.message}")
            if self.engines[w] is None:  # its envs, engines and all, are made before its first reply
                pidfds = {pid: _pidfd(pid) for pid in _children(self.procs[w].pid or 0)}
                self.engines[w] = {fd: pid for pid, fd in pidfds.items() if fd is not None}
            return reply
        self._died(w)

    def _died(self, w: int) -> NoReturn:
        proc = self.procs[w]
        proc.join(timeout=5)
        self._reap(w)
        code = proc.exitcode
        how = (
            "is still running"
            if code is None
            else f"was killed by {signal.Signals(-code).name}"
            if code < 0
            else f"exited with code {code}"
        )
        raise EnvWorkerDied(f"env worker {w} (pid {proc.pid}) {how}")

    def _reap(self, w: int) -> None:
        """SIGKILL what is left of worker w's process group (its engines: they ignore SIGTERM)."""
        proc = self.procs[w]
        if proc.pid is None:  # never started
            return
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5)
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):  # nothing left of the group
            pass

    def reset(self, seed: int) -> tuple[Any, list[dict[str, Any]]]:
        for w in range(len(self.remotes)):
            self._send(w, ("reset", seed))
        parts = [self._recv(w) for w in range(len(self.remotes))]
        return obs_util.concat([o for o, _ in parts]), [i for _, infos in parts for i in infos]

    def step(self, actions: np.ndarray) -> StepBatch:
        bounds = self.bounds
        for w in range(len(self.remotes)):
            self._send(w, ("step", actions[bounds[w] : bounds[w + 1]]))
        return self._gather()

    def act_and_step(self, act: Callable[[slice], np.ndarray]) -> tuple[np.ndarray, StepBatch]:
        """Double-buffered sampling (`RunConfig.double_buffer`): `act(rows)` chooses the actions of one
        worker's envs (`rows` of the vector env), which go to that worker at once, so its engines step
        while `act` chooses the next worker's. The actions of all envs and their step, as `step` returns it."""
        chosen = []
        for w in range(len(self.remotes)):
            chosen.append(act(slice(int(self.bounds[w]), int(self.bounds[w + 1]))))
            self._send(w, ("step", chosen[-1]))
        return np.concatenate(chosen), self._gather()

    def _gather(self) -> StepBatch:
        """Every worker's reply to its step command, as one batch (the true final observations put back)."""
        parts = [self._recv(w) for w in range(len(self.remotes))]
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
        """Each worker closes its envs and exits; whatever is left of its group after 10 s is killed."""
        for remote in self.remotes:
            try:
                remote.send(("close", None))
            except OSError:
                pass
        for w, proc in enumerate(self.procs):
            proc.join(timeout=10)
            self._reap(w)
        for remote in self.remotes:
            remote.close()
        for engines in self.engines:
            for fd in engines or {}:
                os.close(fd)
        self.engines = [None] * len(self.engines)


def make_vec_env(cfg) -> SyncVecEnv | ProcVecEnv:
    """The vectorised env of a run: in this process, or over `cfg.env_workers` pinned worker processes."""
    if cfg.env_workers:
        return ProcVecEnv(cfg, cfg.n_envs, cfg.env_workers)
    from oprl_cli.registry import make_env

    return SyncVecEnv([lambda: make_env(cfg)] * cfg.n_envs)
