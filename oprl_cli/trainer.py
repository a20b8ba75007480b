"""THE training loop, shared by every learner and every reward scheme.

Data flows one way (ARCHITECTURE.md, Data flow): env.step -> reward VECTORS -> the learner's storage -> at learning
time the scheme turns vectors into scalars with its CURRENT weights -> learner update -> metrics
dict -> the `log` callback (tracking). Learners and schemes never log.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Protocol, cast

import numpy as np
import torch

from oprl_cli import obs as obs_util
from oprl_cli.assemble import build_population
from oprl_cli.balance import RewardScheme, Trajectory, has_network
from oprl_cli.config import RunConfig
from oprl_cli.env_info import EnvInfo
from oprl_cli.evaluation import EvalResult, evaluate
from oprl_cli.learners.base import Learner, SingleMember, first_bad_parameter
from oprl_cli.population_envs import PopulationEnvs
from oprl_cli.stops import Diverged, Interrupted, check_finite, stop_requests
from oprl_cli.vec_env import StepBatch, stack_steps

LogFn = Callable[[dict[str, float], int], None]
ProgressFn = Callable[[dict[str, Any]], None]


class Checkpointer(Protocol):
    """Where a member's full state goes (runner.RunCheckpointer writes files and flushes the run's metrics)."""

    def due(self, env_steps: int) -> bool: ...

    def save(self, state: dict[str, Any], env_steps: int) -> None: ...


@dataclass
class TrainResult:
    env_steps: int
    episodes: int
    wall_seconds: float
    """The run's training wall time, summed over the processes that trained it (a resumed run: each
    segment's; the greedy evaluation is not in it)."""
    timed_steps: int
    """The env steps trained in `wall_seconds`: `env_steps`, unless the run resumed from a checkpoint that
    predates this clock (then only the steps trained since)."""
    info: EnvInfo
    learner: Learner
    scheme: RewardScheme
    evaluation: EvalResult
    member: int = 0
    """This run's member of `learner` (a population trains several runs in one learner)."""

    def policy_state(self) -> dict[str, torch.Tensor]:
        return self.learner.policy_state(self.member)

    @property
    def mean_sps(self) -> float:
        """Env steps per second of training wall time, over every segment of a resumed run."""
        return self.timed_steps / self.wall_seconds if self.wall_seconds > 0 else float("nan")


class _Episode:
    """Per-env recorder of the running episode: its length, its return vector and its REWARDING steps only
    (all that eq. (8) and the balanced return need; a Doom episode is 1000 screens, a few dozen rewarding)."""

    def __init__(self, reward_dim: int) -> None:
        self.reward_dim = reward_dim
        self._clear()

    def _clear(self) -> None:
        self.obs: list[Any] = []
        self.actions: list[int] = []
        self.rewards: list[np.ndarray] = []
        self.length = 0

    def add(self, obs: Any, action: int, reward: np.ndarray) -> None:
        """A REWARDING step (the trainer counts every step in `length`)."""
        self.obs.append(obs)
        self.actions.append(action)
        self.rewards.append(reward)

    def finish(self, empty_obs: Any) -> Trajectory:
        obs = obs_util.stack(self.obs) if self.obs else empty_obs
        rewards = np.stack(self.rewards) if self.rewards else np.zeros((0, self.reward_dim), np.float32)
        traj = Trajectory(obs, np.asarray(self.actions, dtype=np.int64), rewards, self.length)
        self._clear()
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
        self.reported: dict[str, float] | None = None

    def lap(self, phase: str) -> None:
        now = time.perf_counter()
        self.spent[phase] += now - self.last
        self.last = now
        self.reported = None

    def shares(self) -> dict[str, float]:
        """`perf/share_<phase>`: the fraction of the loop's time since the last call, per phase (the same
        figures for every member that reports before the next lap: they share the loop)."""
        if self.reported is None:
            total = sum(self.spent.values()) or 1.0
            self.reported = {f"perf/share_{k}": v / total for k, v in self.spent.items()}
            self.spent = dict.fromkeys(self.PHASES, 0.0)
        return self.reported


@dataclass
class MemberSpec:
    """One run of a population: its settings and where its metrics, progress and checkpoints go."""

    cfg: RunConfig
    log: LogFn | None = None
    progress: ProgressFn | None = None
    checkpointer: Checkpointer | None = None
    resume: dict[str, Any] | None = None


class _Member:
    """THE trainer state of one member (everything but its learner slice): set up, saved and restored here
    only. `snapshot` is what a checkpoint holds, `restore` continues from one."""

    def __init__(
        self,
        index: int,
        spec: MemberSpec,
        info: EnvInfo,
        scheme: RewardScheme,
        torch_rng: torch.Tensor,
        envs: PopulationEnvs,
    ):
        self.index, self.spec, self.cfg, self.scheme = index, spec, spec.cfg, scheme
        self.log: LogFn = spec.log or (lambda metrics, step: None)
        self.torch_rng, self.envs = torch_rng, envs
        self.obs = envs.reset(index, self.cfg.seed)
        self.empty_obs = obs_util.index(self.obs, slice(0, 0))
        self.running = [_Episode(info.reward_dim) for _ in range(self.cfg.n_envs)]
        self.recent_main: deque[float] = deque(maxlen=20)
        self.window: dict[str, list[float]] = {}
        self.env_steps = self.episodes = self.last_log_steps = 0
        self.last_log_time = self.last_progress = time.perf_counter()
        self.error: BaseException | None = None
        self.due = 0
        # the clock of earlier segments (a resumed run) and where this one started: TrainResult.mean_sps
        self.wall_before, self.timed_before, self.segment_steps = 0.0, 0, 0
        self.segment_start = time.perf_counter()

    def wall_seconds(self) -> float:
        return self.wall_before + time.perf_counter() - self.segment_start

    def timed_steps(self) -> int:
        return self.timed_before + self.env_steps - self.segment_steps

    @property
    def active(self) -> bool:
        return self.error is None and self.env_steps < self.cfg.total_steps

    def policy_may_learn(self) -> bool:
        """The scheme's say (OP-RL holds the policy until its first WeightUpdate, Algorithm 1) and the
        run's `policy_start` (env steps before any policy update: the control of issue 35)."""
        return self.env_steps >= self.cfg.policy_start and self.scheme.policy_may_learn()

    def snapshot(self, learner: Learner, solo: bool) -> dict[str, Any]:
        self.check_parameters(learner)  # never save a diverged state as the latest checkpoint
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "last_log_steps": self.last_log_steps,
            "recent_main": list(self.recent_main),
            "window": self.window,
            "learner": learner.member_state(self.index),
            "scheme": self.scheme.state_dict(),
            "torch_rng": torch.get_rng_state() if solo else self.torch_rng,
            "envs": self.envs.snapshot(self.index),
            "obs": self.obs,
            "running": self.running,
            "wall_seconds": self.wall_seconds(),
            "timed_steps": self.timed_steps(),
        }

    def restore(self, state: dict[str, Any], learner: Learner, solo: bool) -> None:
        learner.load_member_state(self.index, state["learner"])
        self.scheme.load_state_dict(state["scheme"])
        if solo:
            torch.set_rng_state(state["torch_rng"])
        self.torch_rng = state["torch_rng"]
        self.env_steps, self.episodes = state["env_steps"], state["episodes"]
        self.segment_steps = self.env_steps
        # a checkpoint from before the clock was saved: its steps are untimed, not credited to this segment
        self.wall_before, self.timed_before = state.get("wall_seconds", 0.0), state.get("timed_steps", 0)
        self.last_log_steps = state["last_log_steps"]
        self.recent_main.extend(state["recent_main"])
        self.window = state["window"]
        if state["envs"] is not None and self.envs.restore(self.index, state["envs"]):
            self.obs, self.running = state["obs"], state["running"]
        else:
            fresh = int(np.random.SeedSequence([self.cfg.seed, self.env_steps]).generate_state(1)[0] % 2**31)
            self.obs = self.envs.reset(self.index, fresh)
            learner.restart_episodes(self.index)

    def check_parameters(self, learner: Learner) -> None:
        bad = learner.bad_parameter(self.index)
        if bad is not None:
            raise Diverged(f"non-finite parameter learner.{bad} at env step {self.env_steps}")
        bad = first_bad_parameter(self.scheme.net) if has_network(self.scheme) else None
        if bad is not None:
            raise Diverged(f"non-finite parameter weight_net.{bad} at env step {self.env_steps}")

    @contextmanager
    def own_torch_rng(self, solo: bool) -> Iterator[None]:
        """In a population, torch's RNG stream of this member (OP-RL's weight net re-initialisation draws
        from it), so a member draws what it would draw alone; alone, torch's global stream as it goes."""
        if solo:
            yield
            return
        outer = torch.get_rng_state()
        torch.set_rng_state(self.torch_rng)
        try:
            yield
        finally:
            self.torch_rng = torch.get_rng_state()
            torch.set_rng_state(outer)


def train(
    cfg: RunConfig,
    log: LogFn | None = None,
    progress: ProgressFn | None = None,
    checkpointer: Checkpointer | None = None,
    resume: dict[str, Any] | None = None,
) -> TrainResult:
    """Train one run: a population of one (see `train_population`); its error, if any, is raised."""
    (result,) = train_population([MemberSpec(cfg, log, progress, checkpointer, resume)])
    if isinstance(result, BaseException):
        raise result
    return result


def train_population(specs: list[MemberSpec]) -> list[TrainResult | BaseException]:
    """Train every member of `specs` for its `total_steps` env steps, in lockstep, in THE loop below.

    Each member has its own envs, scheme, replay rows, RNG streams, target network and optimiser state;
    their networks are stacked when the learner batches (DQN). A member whose run fails (a deliberate
    `fail_at_step`, a divergence) stops alone and is returned as its exception; the others go on.

    With a member's `checkpointer`, its full state is saved when it says so, and on SIGINT/SIGTERM before
    `Interrupted` is raised (every member saved first). With `resume` (a saved state), the member continues
    from it: exactly, when the envs could be saved (pure-Python envs such as charging & delivery); envs that
    cannot be pickled (ViZDoom) start fresh episodes at the resume point, seeded from (seed, env steps), and
    the unfinished episodes and A2C's unfinished rollout at the checkpoint are dropped.
    """
    info, schemes, learner, rngs = build_population([s.cfg for s in specs])
    solo = len(specs) == 1
    names = info.objective_names
    members: list[_Member] = []
    envs = PopulationEnvs([s.cfg for s in specs])
    try:
        for i, spec in enumerate(specs):
            members.append(_Member(i, spec, info, schemes[i], rngs[i], envs))
            if spec.resume is not None:
                members[i].restore(spec.resume, learner, solo)
        for mem in members:
            mem.segment_start = time.perf_counter()
        clock = _Clock()
        # double-buffered sampling (RunConfig.double_buffer): a run alone, its envs in >= 2 worker processes
        in_parts = solo and specs[0].cfg.double_buffer and isinstance(learner, SingleMember) and envs.parts(0) > 1
        with stop_requests() as stop:
            while any(mem.active for mem in members):
                # 1. act in every member's envs with its exploring policy
                live = [mem for mem in members if mem.active]
                if in_parts:
                    actions, steps = _act_in_parts(members[0], cast(SingleMember, learner), envs, clock)
                else:
                    actions = learner.act(
                        [mem.obs for mem in members], [m.env_steps if m.active else None for m in members]
                    )
                    clock.lap("act")
                    steps = envs.step(actions, [mem.index for mem in live])
                clock.lap("env")
                stepped = []
                for mem in live:
                    if isinstance(step := steps[mem.index], BaseException):
                        mem.error = step  # its envs failed: this member's run fails alone
                    else:
                        stepped.append(mem)
                if stepped:
                    # every stepped member's (obs, actions, step) stacked [k, n_envs, ...]: one replay write
                    obs = obs_util.stack_members([mem.obs for mem in stepped])
                    acted = np.stack([actions[mem.index] for mem in stepped])
                    batch = stack_steps([cast(StepBatch, steps[mem.index]) for mem in stepped])
                    try:
                        learner.observe([mem.index for mem in stepped], obs, acted, batch)
                    except Exception as exc:  # noqa: BLE001 -- a batched write fails every member in it
                        for mem in stepped:
                            mem.error = exc
                        stepped = []
                    clock.lap("store")
                    if stepped:
                        _after_step(stepped, obs, acted, batch, learner, names, clock, solo)
                # 4. learn: the learner's own schedule, on batches scalarised with each member's current weights
                # (a batch drawn while the scheme holds the policy back is dropped: A2C's rollout restarts)
                for round_ in range(max((mem.due for mem in live), default=0)):
                    batches = {}
                    for mem in live:
                        if mem.active and mem.due > round_:
                            batch = learner.next_batch(mem.index)
                            if mem.policy_may_learn():
                                batches[mem.index] = batch
                    try:
                        results = learner.update(batches, schemes)
                    except Exception as exc:  # noqa: BLE001 -- a batched step fails every member in it
                        for m in batches:
                            members[m].error = exc
                        continue
                    for m, metrics in results.items():
                        mem = members[m]
                        _fail_alone(mem, _record, mem, metrics)
                clock.lap("update")
                # 5. periodic learner metrics, progress and checkpoints
                for mem in live:
                    _fail_alone(mem, _report, mem, learner, names, clock)
                if stop:
                    for mem in members:
                        if mem.error is None and mem.spec.checkpointer is not None:
                            _save(mem, mem.spec.checkpointer, learner, solo)
                    saved = all(m.spec.checkpointer is not None for m in members)
                    raise Interrupted(stop["signal"], max(m.env_steps for m in members), saved)
                for mem in live:
                    ckpt = mem.spec.checkpointer
                    if ckpt is not None and mem.active and ckpt.due(mem.env_steps):
                        _fail_alone(mem, _save, mem, ckpt, learner, solo)
                clock.lap("log")
    finally:
        envs.close()
    clocks = [(mem.wall_seconds(), mem.timed_steps()) for mem in members]  # the loop's end, before any evaluation
    out: list[TrainResult | BaseException] = []
    for mem, (wall, timed) in zip(members, clocks, strict=True):
        if mem.error is None:
            _fail_alone(mem, mem.check_parameters, learner)
        if mem.error is not None:
            out.append(mem.error)
            continue
        evaluation = evaluate(mem.cfg, info, learner, mem.scheme, mem.cfg.eval_episodes, member=mem.index)
        out.append(
            TrainResult(mem.env_steps, mem.episodes, wall, timed, info, learner, mem.scheme, evaluation, mem.index)
        )
    return out


def _act_in_parts(
    mem: _Member, learner: SingleMember, envs: PopulationEnvs, clock: _Clock
) -> tuple[list[np.ndarray], dict[int, StepBatch | BaseException]]:
    """Phase 1 double-buffered: the policy acts on one env worker's envs at a time, and each worker steps
    as soon as its actions are chosen, while the policy acts on the next one's (`ProcVecEnv.act_and_step`)."""

    def act(rows: slice) -> np.ndarray:
        clock.lap("env")
        chosen = learner.act_rows(obs_util.index(mem.obs, rows), mem.env_steps, rows)
        clock.lap("act")
        return chosen

    actions, step = envs.act_and_step(mem.index, act)
    # where the envs failed there are no actions to store: the member ends with `step`, its error
    return [actions if actions is not None else np.zeros(mem.cfg.n_envs, np.int64)], {mem.index: step}


def _fail_alone(mem: _Member, work: Callable[..., None], *args: Any) -> None:
    """Run one member's share of an iteration; an error ends that member only (it is its run's error)."""
    try:
        work(*args)
    except Exception as exc:  # noqa: BLE001 -- returned to the member's runner, which records it
        mem.error = exc


def _after_step(
    mems: list[_Member],
    obs: Any,
    actions: np.ndarray,
    batch: StepBatch,
    learner: Learner,
    names: tuple[str, ...],
    clock: _Clock,
    solo: bool,
) -> None:
    """The stepped members' share of the iteration after the learner stored their step (`batch` and
    `obs`, `actions`: [k, n_envs, ...], row k member mems[k]): their running episodes keep the
    REWARDING steps, finished episodes go to each scheme and tracking, OP-RL balances when due, and the
    learner's updates due are counted. Rows are found for all members at once; an error ends its member only."""
    for k, i in zip(*np.nonzero(batch.rewards.any(axis=-1)), strict=True):
        mems[k].running[i].add(obs_util.index(obs, (k, i)), int(actions[k, i]), batch.rewards[k, i])
    ends: dict[int, list[int]] = {}
    for k, j in zip(*np.nonzero(batch.terminated | batch.truncated), strict=True):
        ends.setdefault(int(k), []).append(int(j))
    for k, mem in enumerate(mems):
        _fail_alone(mem, _member_tail, mem, obs_util.index(batch.obs, k), ends.get(k, []), learner, names, clock, solo)
    clock.lap("episodes")


def _member_tail(
    mem: _Member,
    next_obs: Any,
    ended: list[int],
    learner: Learner,
    names: tuple[str, ...],
    clock: _Clock,
    solo: bool,
) -> None:
    cfg, scheme = mem.cfg, mem.scheme
    for ep in mem.running:
        ep.length += 1
    mem.obs = next_obs
    before = mem.env_steps
    mem.env_steps += cfg.n_envs
    if 0 < cfg.fail_at_step <= mem.env_steps:
        raise RuntimeError(f"fail_at_step={cfg.fail_at_step} reached (a deliberate test failure)")

    # 2. finished episodes go to the scheme (OP-RL's trajectory buffer) and to tracking
    for j in ended:
        traj = mem.running[j].finish(mem.empty_obs)
        scheme.observe_episode(traj)
        totals = traj.rewards.sum(axis=0)
        mem.episodes += 1
        mem.recent_main.append(float(totals[0]))
        ep_metrics = {f"rollout/{n}": float(v) for n, v in zip(names, totals, strict=True)}
        ep_metrics["rollout/ep_len"] = float(traj.length)
        ep_metrics["rollout/balanced_return"] = _balanced_return(scheme, traj)
        mem.log(ep_metrics, mem.env_steps)

    # 3. balance: OP-RL's WeightUpdate phase once its buffer holds M trajectories
    if scheme.ready():
        clock.lap("episodes")
        with mem.own_torch_rng(solo):
            balancer = scheme.update()
        check_finite(balancer, mem.env_steps)
        mem.check_parameters(learner)
        mem.log(balancer, mem.env_steps)
        clock.lap("balance")
    mem.due = learner.updates_due(mem.index, before, mem.env_steps)


def _save(mem: _Member, ckpt: Checkpointer, learner: Learner, solo: bool) -> None:
    ckpt.save(mem.snapshot(learner, solo), mem.env_steps)


def _record(mem: _Member, metrics: dict[str, float]) -> None:
    check_finite(metrics, mem.env_steps)
    for key, value in metrics.items():
        mem.window.setdefault(key, []).append(value)


def _report(mem: _Member, learner: Learner, names: tuple[str, ...], clock: _Clock) -> None:
    cfg, now = mem.cfg, time.perf_counter()
    if mem.env_steps - mem.last_log_steps >= cfg.log_interval or mem.env_steps >= cfg.total_steps:
        metrics = {k: float(np.mean(v)) for k, v in mem.window.items()}
        metrics.update(learner.log_extras(mem.index, mem.env_steps))
        metrics["perf/sps"] = (mem.env_steps - mem.last_log_steps) / max(now - mem.last_log_time, 1e-9)
        metrics["perf/env_workers"] = float(mem.envs.live_workers(mem.index))
        metrics.update(clock.shares())
        mem.log(metrics, mem.env_steps)
        mem.window = {}
        mem.last_log_steps, mem.last_log_time = mem.env_steps, now
    if mem.spec.progress and (now - mem.last_progress > 0.25 or mem.env_steps >= cfg.total_steps):
        main = float(np.mean(mem.recent_main)) if mem.recent_main else 0.0
        mem.spec.progress(
            {
                "env_steps": mem.env_steps,
                "total_steps": cfg.total_steps,
                "episodes": mem.episodes,
                "main": main,
                "main_name": names[0],
            }
        )
        mem.last_progress = now
