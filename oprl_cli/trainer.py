"""THE training loop, shared by every learner and every reward scheme.

Data flows one way (DESIGN.md): env.step -> reward VECTORS -> the learner's storage -> at learning
time the scheme turns vectors into scalars with its CURRENT weights -> learner update -> metrics
dict -> the `log` callback (tracking). Learners and schemes never log.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import pandas as pd
import torch

from oprl_cli import obs as obs_util
from oprl_cli.balance import RewardScheme, Trajectory, has_network, make_scheme
from oprl_cli.config import RunConfig
from oprl_cli.learners.a2c import A2C
from oprl_cli.learners.dqn import DQN
from oprl_cli.registry import EnvInfo, env_info, make_env
from oprl_cli.vec_env import make_vec_env

Learner = DQN | A2C

LogFn = Callable[[dict[str, float], int], None]
ProgressFn = Callable[[dict[str, Any]], None]


class Checkpointer(Protocol):
    """Where the loop's full state goes (runner.RunCheckpointer writes files and flushes the run's metrics)."""

    def due(self, env_steps: int) -> bool: ...

    def save(self, state: dict[str, Any], env_steps: int) -> None: ...


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM: the loop stopped at a consistent point after saving a checkpoint."""

    def __init__(self, signame: str, env_steps: int, saved: bool):
        super().__init__(f"{signame} at env step {env_steps}")
        self.signame, self.env_steps, self.saved = signame, env_steps, saved
        self.run_id: str | None = None  # filled in by the runner


class Diverged(RuntimeError):
    """A loss, a metric or a parameter became NaN or Inf: the run is aborted (its last good checkpoint kept)."""


@contextmanager
def _stop_requests() -> Iterator[dict[str, str]]:
    """SIGINT / SIGTERM set a flag the loop checks once per iteration (so it stops where its state is
    consistent); a second SIGINT (Ctrl-C twice) interrupts at once, a repeated SIGTERM (a sweep driver
    forwarding the stop) is ignored. Only in the main thread (elsewhere: no handlers)."""
    flag: dict[str, str] = {}
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, frame):
        if flag:
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            return
        flag["signal"] = signal.Signals(signum).name

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _check_finite(values: dict[str, float], env_steps: int) -> None:
    """Losses must stay finite (other metrics may be NaN by definition, e.g. an explained variance of
    constant returns)."""
    bad = {k: v for k, v in values.items() if "loss" in k and not math.isfinite(v)}
    if bad:
        named = ", ".join(f"{k} = {v}" for k, v in bad.items())
        raise Diverged(f"non-finite {named} at env step {env_steps}")


def _check_parameters(modules: dict[str, torch.nn.Module], env_steps: int) -> None:
    for name, module in modules.items():
        for pname, param in module.named_parameters():
            if not torch.isfinite(param).all():
                raise Diverged(f"non-finite parameter {name}.{pname} at env step {env_steps}")


@dataclass
class EvalResult:
    metrics: dict[str, float]
    """`eval/<objective>` means over episodes, plus `eval/ep_len` and `eval/balanced_return`."""
    trace: pd.DataFrame
    """One row per step: state at the decision, action, weight per objective, reward vector."""
    frames: list[np.ndarray] | None = None
    """With `record`: the RGB frame before each step of episode 0, and the last one."""


@dataclass
class TrainResult:
    env_steps: int
    episodes: int
    wall_seconds: float
    info: EnvInfo
    learner: Learner
    scheme: RewardScheme
    evaluation: EvalResult


def build(cfg: RunConfig) -> tuple[EnvInfo, RewardScheme, Learner]:
    """Seed torch and build the scheme and the learner for `cfg` (also used by `oprl eval`)."""
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    probe = make_env(cfg)
    info = env_info(probe)
    probe.close()
    scheme = make_scheme(cfg.scheme, info, np.random.default_rng([cfg.seed, 1]))
    if cfg.learner == "a2c":
        learner: Learner = A2C(cfg.a2c, info, cfg.gamma, cfg.n_envs, cfg.discount_ticks)
    else:
        rng = np.random.default_rng([cfg.seed, 0])
        learner = DQN(cfg.dqn, info, cfg.gamma, cfg.total_steps, rng, cfg.discount_ticks)
    return info, scheme, learner


class _Episode:
    """Per-env recorder of the running episode: its length, its return vector and its REWARDING steps only
    (all that eq. (8) and the balanced return need; a Doom episode is 1000 screens, a few dozen rewarding)."""

    def __init__(self, reward_dim: int) -> None:
        self.reward_dim = reward_dim
        self.obs: list[Any] = []
        self.actions: list[int] = []
        self.rewards: list[np.ndarray] = []
        self.length = 0

    def add(self, batch_obs: Any, i: int, action: int, reward: np.ndarray) -> None:
        """Step of env `i` of the vector step whose observations are `batch_obs` (sliced only if rewarding)."""
        self.length += 1
        if reward.any():
            self.obs.append(obs_util.index(batch_obs, i))
            self.actions.append(action)
            self.rewards.append(reward)

    def finish(self, empty_obs: Any) -> Trajectory:
        obs = obs_util.stack(self.obs) if self.obs else empty_obs
        rewards = np.stack(self.rewards) if self.rewards else np.zeros((0, self.reward_dim), np.float32)
        traj = Trajectory(obs, np.asarray(self.actions, dtype=np.int64), rewards, self.length)
        self.__init__(self.reward_dim)
        return traj


def _balanced_return(scheme: RewardScheme, traj: Trajectory) -> float:
    if not len(traj.actions):
        return 0.0
    r = scheme.scalarize(obs_util.to_tensor(traj.obs), torch.from_numpy(traj.actions), torch.from_numpy(traj.rewards))
    return float(r.sum())


class _Clock:
    """Where the loop's wall time goes: `lap(phase)` charges the time since the previous lap to `phase`."""

    PHASES = ("act", "env", "store", "episodes", "balance", "update", "log")

    def __init__(self) -> None:
        self.spent = dict.fromkeys(self.PHASES, 0.0)
        self.last = time.perf_counter()

    def lap(self, phase: str) -> None:
        now = time.perf_counter()
        self.spent[phase] += now - self.last
        self.last = now

    def shares(self) -> dict[str, float]:
        """`perf/share_<phase>`: the fraction of the loop's time since the last call, per phase."""
        total = sum(self.spent.values()) or 1.0
        out = {f"perf/share_{k}": v / total for k, v in self.spent.items()}
        self.spent = dict.fromkeys(self.PHASES, 0.0)
        return out


def train(
    cfg: RunConfig,
    log: LogFn | None = None,
    progress: ProgressFn | None = None,
    checkpointer: Checkpointer | None = None,
    resume: dict[str, Any] | None = None,
) -> TrainResult:
    """Train `cfg.learner` on `cfg.env` under `cfg.scheme` for `cfg.total_steps` env steps.

    With `checkpointer`, the loop's full state is saved when it says so, and on SIGINT/SIGTERM before
    raising `Interrupted`. With `resume` (a saved state), training continues from it: exactly, when the
    envs could be saved (pure-Python envs such as charging & delivery); envs that cannot be pickled (ViZDoom)
    start fresh episodes at the resume point, seeded from (seed, env steps), and the unfinished episodes
    and A2C's unfinished rollout at the checkpoint are dropped.
    """
    log = log or (lambda metrics, step: None)
    info, scheme, learner = build(cfg)
    names = info.objective_names
    venv = make_vec_env(cfg)
    obs, _ = venv.reset(seed=cfg.seed)
    empty_obs = obs_util.index(obs, slice(0, 0))
    running = [_Episode(info.reward_dim) for _ in range(cfg.n_envs)]
    recent_main: deque[float] = deque(maxlen=20)
    window: dict[str, list[float]] = {}
    env_steps = episodes = 0
    last_log_steps = 0
    if resume is not None:
        learner.load_state_dict(resume["learner"])
        scheme.load_state_dict(resume["scheme"])
        torch.set_rng_state(resume["torch_rng"])
        env_steps, episodes, last_log_steps = resume["env_steps"], resume["episodes"], resume["last_log_steps"]
        recent_main.extend(resume["recent_main"])
        window = resume["window"]
        if resume["envs"] is not None and venv.restore(resume["envs"]):
            obs, running = resume["obs"], resume["running"]
        else:
            fresh = int(np.random.SeedSequence([cfg.seed, env_steps]).generate_state(1)[0] % 2**31)
            obs, _ = venv.reset(seed=fresh)
            learner.restart_episodes()
    modules = {"learner": learner.net if isinstance(learner, A2C) else learner.q}
    if has_network(scheme):
        modules["weight_net"] = scheme.net

    def snapshot() -> dict[str, Any]:
        _check_parameters(modules, env_steps)  # never save a diverged state as the latest checkpoint
        return {
            "env_steps": env_steps,
            "episodes": episodes,
            "last_log_steps": last_log_steps,
            "recent_main": list(recent_main),
            "window": window,
            "learner": learner.state_dict(),
            "scheme": scheme.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "envs": venv.snapshot(),
            "obs": obs,
            "running": running,
        }

    start = last_log_time = last_progress = time.perf_counter()
    clock = _Clock()
    try:
        with _stop_requests() as stop:
            while env_steps < cfg.total_steps:
                # 1. act in the envs with the learner's exploring policy
                actions = learner.act(obs, env_steps)
                clock.lap("act")
                step = venv.step(actions)
                clock.lap("env")
                learner.observe(obs, actions, step)
                for i, ep in enumerate(running):
                    ep.add(obs, i, int(actions[i]), step.rewards[i])
                obs = step.obs
                clock.lap("store")
                before, env_steps = env_steps, env_steps + cfg.n_envs
                if 0 < cfg.fail_at_step <= env_steps:
                    raise RuntimeError(f"fail_at_step={cfg.fail_at_step} reached (a deliberate test failure)")

                # 2. finished episodes go to the scheme (OP-RL's trajectory buffer) and to tracking
                for i in np.flatnonzero(step.terminated | step.truncated):
                    traj = running[i].finish(empty_obs)
                    scheme.observe_episode(traj)
                    totals = traj.rewards.sum(axis=0)
                    episodes += 1
                    recent_main.append(float(totals[0]))
                    ep_metrics = {f"rollout/{n}": float(v) for n, v in zip(names, totals, strict=True)}
                    ep_metrics["rollout/ep_len"] = float(traj.length)
                    ep_metrics["rollout/balanced_return"] = _balanced_return(scheme, traj)
                    log(ep_metrics, env_steps)
                clock.lap("episodes")

                # 3. balance: OP-RL's WeightUpdate phase once its buffer holds M trajectories
                if scheme.ready():
                    balancer = scheme.update()
                    _check_finite(balancer, env_steps)
                    _check_parameters({"weight_net": modules["weight_net"]}, env_steps)
                    log(balancer, env_steps)
                clock.lap("balance")

                # 4. learn: the learner's own schedule, on batches scalarised with the current weights
                # (a batch drawn while the scheme holds the policy back is dropped: A2C's rollout restarts)
                for _ in range(learner.updates_due(before, env_steps)):
                    batch = learner.next_batch()
                    if not scheme.policy_may_learn():
                        continue
                    metrics = learner.update(batch, scheme)
                    _check_finite(metrics, env_steps)
                    for key, value in metrics.items():
                        window.setdefault(key, []).append(value)
                clock.lap("update")

                # 5. periodic learner metrics, progress and checkpoints
                now = time.perf_counter()
                if env_steps - last_log_steps >= cfg.log_interval or env_steps >= cfg.total_steps:
                    metrics = {k: float(np.mean(v)) for k, v in window.items()}
                    if isinstance(learner, DQN):
                        metrics["rollout/epsilon"] = learner.epsilon(env_steps)
                    metrics["perf/sps"] = (env_steps - last_log_steps) / max(now - last_log_time, 1e-9)
                    metrics.update(clock.shares())
                    log(metrics, env_steps)
                    window = {}
                    last_log_steps, last_log_time = env_steps, now
                if progress and (now - last_progress > 0.25 or env_steps >= cfg.total_steps):
                    main = float(np.mean(recent_main)) if recent_main else 0.0
                    progress(
                        {
                            "env_steps": env_steps,
                            "total_steps": cfg.total_steps,
                            "episodes": episodes,
                            "main": main,
                            "main_name": names[0],
                        }
                    )
                    last_progress = now
                if stop:
                    if checkpointer is not None:
                        checkpointer.save(snapshot(), env_steps)
                    raise Interrupted(stop["signal"], env_steps, checkpointer is not None)
                if checkpointer is not None and env_steps < cfg.total_steps and checkpointer.due(env_steps):
                    checkpointer.save(snapshot(), env_steps)
                clock.lap("log")
    finally:
        venv.close()
    wall = time.perf_counter() - start
    _check_parameters(modules, env_steps)
    evaluation = evaluate(cfg, info, learner, scheme, cfg.eval_episodes)
    return TrainResult(env_steps, episodes, wall, info, learner, scheme, evaluation)


def evaluate(
    cfg: RunConfig, info: EnvInfo, learner: Learner, scheme: RewardScheme, episodes: int, record: bool = False
) -> EvalResult:
    """Greedy episodes (no exploration); returns per-objective means, a step-by-step trace and, with
    `record`, the frames of the first episode."""
    env = make_env(cfg, render_mode="rgb_array" if record else None)
    frames: list[np.ndarray] | None = [] if record else None
    names = info.objective_names
    rows: list[dict[str, Any]] = []
    totals, lengths, balanced = [], [], []
    try:
        for episode in range(episodes):
            obs, state = env.reset(seed=cfg.seed + 10_000 + episode)
            policy = learner.policy()
            done, t, ret_w = False, 0, 0.0
            total = np.zeros(info.reward_dim)
            while not done:
                if frames is not None and episode == 0:
                    frames.append(env.render())
                action = policy(obs)
                with torch.no_grad():
                    batch = obs_util.to_tensor(obs_util.stack([obs]))
                    w = scheme.weights(batch, torch.tensor([action]))[0].numpy()
                next_obs, reward, term, trunc, next_state = env.step(action)
                described = _scalars(state)
                if not described and isinstance(obs, np.ndarray) and obs.ndim == 1:  # e.g. an mo: env
                    described = {f"obs{i}": v.item() for i, v in enumerate(obs)}
                row = {"episode": episode, "step": t, **described, "action": action}
                row.update({f"w_{n}": float(v) for n, v in zip(names, w, strict=True)})
                row.update({f"r_{n}": float(v) for n, v in zip(names, reward, strict=True)})
                rows.append(row)
                total += reward
                ret_w += float(np.dot(w, reward))
                obs, state, done, t = next_obs, next_state, term or trunc, t + 1
            if frames is not None and episode == 0:
                frames.append(env.render())
            totals.append(total)
            lengths.append(t)
            balanced.append(ret_w)
    finally:
        env.close()
    mean = np.mean(totals, axis=0)
    metrics = {f"eval/{n}": float(v) for n, v in zip(names, mean, strict=True)}
    metrics["eval/ep_len"] = float(np.mean(lengths))
    metrics["eval/balanced_return"] = float(np.mean(balanced))
    return EvalResult(metrics, pd.DataFrame(rows), frames)


def _scalars(info: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in info.items() if np.isscalar(v)}
