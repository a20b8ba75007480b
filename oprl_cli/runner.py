"""One tracked run: create the MLflow run, train, save artifacts, evaluate, end with a status.

The CLI's `train` and (later) every sweep child go through `execute`, so a run looks the same in
the store however it was started.
"""

from __future__ import annotations

import os
import resource
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from oprl_cli import checkpoint
from oprl_cli.assemble import build
from oprl_cli.balance import has_network
from oprl_cli.config import CheckpointConfig, ConfigError, RunConfig, from_toml
from oprl_cli.evaluation import EvalResult, evaluate
from oprl_cli.registry import check_config, make_checked, probe
from oprl_cli.stops import EnvWorkerDied, Interrupted
from oprl_cli.tracking import PARENT_TAG, PROCESS_DIED, RunHandle, Tracker
from oprl_cli.trainer import MemberSpec, ProgressFn, TrainResult, train_population


def experiment_name(env: str) -> str:
    return f"oprl-{env}"


_NOTES = {
    "delivery": "the 5x5 charging & delivery grid world, DQN (Sec. VI-B). `oprl table --env delivery` reads "
    "these runs for Tables I-II, the baselines table and Figs. 6-7.",
    "doom": "ViZDoom defend-the-line with acid, medkits and clips, A2C (Sec. VI-C). `oprl table --env doom` "
    "reads these runs for Table III, the baselines table and Figs. 8-10.",
}


def store_runs_view(tracker: Any, env: str) -> None:
    """Store the runs view the printed link opens (Tracker.share_view) for `env`'s experiment, with every
    sweep run in it expanded: what a sweep does at its start and `make browser-check` on an older store."""
    sweeps = [r.info.run_id for r in tracker.search_runs(experiment_name(env)) if r.data.tags.get("sweep")]
    tracker.share_view(experiment_name(env), list(probe(env).objective_names), sweeps)


def experiment_note(env: str) -> str:
    """The description MLflow's UI shows on the experiment page of `env`'s runs."""
    what = _NOTES.get(
        env, f"the MO-Gymnasium env {env.removeprefix('mo:')}, DQN. `oprl table --env {env}` reads these runs."
    )
    return (
        "OP-RL (Orientation-Preserving Rewards' Balancing in Reinforcement Learning): runs of " + what + " A sweep "
        "(`oprl compare`) is one run with its children nested under it; each child's params are its full config, "
        "its metrics the training curves (rollout/, train/, balancer/) and the greedy evaluation (eval/)."
    )


@dataclass
class RunOutcome:
    run_id: str
    run_name: str
    env_steps: int
    episodes: int
    wall_seconds: float
    evaluation: EvalResult
    mean_sps: float


def _log_evaluation(handle: RunHandle, evaluation: EvalResult, step: int, trace_path: str) -> None:
    handle.log_metrics(evaluation.metrics, step)
    handle.log_text(evaluation.trace.to_csv(index=False), trace_path)
    handle.flush()


def process_identity() -> dict[str, str]:
    """Tags that tell whether the process running a run is still alive: host, pid, pid start time; in a
    Ray task also the node that ran it (`ray_node_id`: several nodes may share one host)."""
    tags = {"host": socket.gethostname(), "pid": str(os.getpid()), "pid_start": _start_time(os.getpid())}
    ray = sys.modules.get("ray")  # never imported here: only a process that already runs Ray has it
    if ray is not None and ray.is_initialized():
        tags["ray_node_id"] = ray.get_runtime_context().get_node_id()
    return tags


def _start_time(pid: int) -> str:
    try:  # field 22 of /proc/<pid>/stat: start time in clock ticks since boot (tells a reused pid apart)
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return ""


def stale(run: Any, now: float | None = None) -> bool:
    """True for a RUNNING run whose process is gone: on this host by its pid (and start time); on another
    host when its last heartbeat (set at every checkpoint) is older than STALE_AFTER_S."""
    tags = run.data.tags
    if tags.get("host") == socket.gethostname() and tags.get("pid", "").isdigit():
        return _start_time(int(tags["pid"])) != tags.get("pid_start")
    beat = float(tags.get("heartbeat", run.info.start_time / 1000))
    return (now or time.time()) - beat > STALE_AFTER_S


STALE_AFTER_S = 900.0
"""A RUNNING run on another host with no checkpoint for this long is taken as dead."""


class RunCheckpointer:
    """The trainer's checkpoints for one run: file first, then the run's metrics up to that step, then a
    heartbeat tag (so the store never runs ahead of the newest checkpoint)."""

    def __init__(self, cfg: CheckpointConfig, directory: Path, handle: RunHandle):
        self.cfg, self.directory, self.handle = cfg, directory, handle
        self.last_time, self.last_steps = time.monotonic(), 0
        self.saved = 0

    def due(self, env_steps: int) -> bool:
        by_time = self.cfg.every_seconds > 0 and time.monotonic() - self.last_time >= self.cfg.every_seconds
        by_steps = self.cfg.every_steps > 0 and env_steps - self.last_steps >= self.cfg.every_steps
        return by_time or by_steps

    def save(self, state: dict[str, Any], env_steps: int) -> None:
        state["pending_metrics"] = self.handle.pending()
        checkpoint.save(self.directory, env_steps, state, self.cfg.keep)
        self.handle.flush()
        self.handle.set_tags({"heartbeat": f"{time.time():.0f}", "checkpoint_step": str(env_steps)})
        self.last_time, self.last_steps = time.monotonic(), env_steps
        self.saved += 1


def resumable(run: Any) -> bool:
    """A run that `--resume` (and a sweep rerun) continues: KILLED, closed because its process died, or
    RUNNING with its process gone."""
    status = run.info.status
    return (
        status == "KILLED"
        or (status == "FAILED" and run.data.tags.get(PROCESS_DIED) == "true")
        or (status == "RUNNING" and stale(run))
    )


def resume_config(tracker: Tracker, run_id: str, env: str | None = None) -> RunConfig:
    """The settings of a run that can be resumed; ConfigError naming why not otherwise."""
    _, run = tracker.open_run(run_id)
    run_env = run.data.tags.get("env")
    if env is not None and run_env and run_env != env:
        raise ConfigError(f"--resume {run_id}: that is a {run_env} run, not {env}; drop --env or pick a {env} run")
    status = run.info.status
    if status == "FINISHED":
        raise ConfigError(f"--resume {run_id}: the run is FINISHED; nothing to resume")
    if status == "RUNNING" and not stale(run):
        where = f"pid {run.data.tags.get('pid', '?')} on {run.data.tags.get('host', '?')}"
        raise ConfigError(f"--resume {run_id}: the run is still RUNNING ({where}); stop it first")
    try:
        cfg = from_toml(tracker.download_text(run_id, "config.toml"))
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"--resume {run_id}: the run has no readable config.toml ({type(exc).__name__})") from None
    check_config(cfg)  # the env builds (or one line: ConfigError, EnvStartError) before the run is reopened
    return cfg


def execute(
    cfg: RunConfig,
    tracker: Tracker,
    command: str,
    parent_run_id: str | None = None,
    progress: ProgressFn | None = None,
    resume_run_id: str | None = None,
    notify: Callable[[str], None] | None = None,
) -> RunOutcome:
    """Train `cfg` as one MLflow run; the run ends FINISHED, FAILED (error tagged) or KILLED (checkpoint
    saved). With `resume_run_id`, continue that run from its newest readable checkpoint (or from the start
    when it had none), in the same MLflow run. A population of one (`execute_population`); its error is raised."""
    (outcome,) = execute_population(
        [PopulationRun(cfg, progress, resume_run_id)], tracker, command, parent_run_id, notify
    )
    if isinstance(outcome, BaseException):
        raise outcome
    return outcome


@dataclass
class PopulationRun:
    """One member of `execute_population`: its settings, its progress callback, the run it resumes."""

    cfg: RunConfig
    progress: ProgressFn | None = None
    resume_run_id: str | None = None


def execute_population(
    runs: list[PopulationRun],
    tracker: Tracker,
    command: str,
    parent_run_id: str | None = None,
    notify: Callable[[str], None] | None = None,
) -> list[RunOutcome | BaseException]:
    """Train `runs` as one population (trainer.train_population), each its own MLflow run with the params,
    tags, artifacts, evaluation and checkpoints a single run has. A member that fails ends FAILED alone and
    is returned as its exception. Interrupted (SIGINT/SIGTERM), every member's checkpoint is saved, every
    run ends KILLED and `Interrupted` is raised."""
    notify = notify or (lambda message: None)
    opened: list[tuple[RunHandle, RunCheckpointer, dict[str, Any] | None]] = []
    try:
        for run in runs:
            opened.append(_open_run(run.cfg, tracker, command, parent_run_id, run.resume_run_id, notify))
    except BaseException:
        for handle, _, _ in opened:
            handle.finish("KILLED")
        raise
    specs = [
        MemberSpec(run.cfg, handle.log_metrics, run.progress, ckpt, state)
        for run, (handle, ckpt, state) in zip(runs, opened, strict=True)
    ]
    try:
        results = train_population(specs)
    except KeyboardInterrupt as exc:
        for handle, _, _ in opened:
            if isinstance(exc, Interrupted):
                exc.run_id = handle.run_id  # the loop saved a checkpoint and flushed just before
            else:
                handle.drop_pending()  # stopped at an arbitrary point: keep the store at the last checkpoint
            handle.finish("KILLED")
        raise
    except BaseException as exc:
        for handle, _, _ in opened:
            _fail(handle, exc)
        raise
    outcomes: list[RunOutcome | BaseException] = []
    for run, (handle, ckpt, _), result in zip(runs, opened, results, strict=True):
        if isinstance(result, BaseException):
            _fail(handle, result)
            outcomes.append(result)
            continue
        try:
            outcomes.append(_finish_run(run.cfg, handle, ckpt, result))
        except Exception as exc:  # noqa: BLE001 -- this member's artifacts failed; the others still finish
            _fail(handle, exc)
            outcomes.append(exc)
    return outcomes


def _open_run(
    cfg: RunConfig,
    tracker: Tracker,
    command: str,
    parent_run_id: str | None,
    resume_run_id: str | None,
    notify: Callable[[str], None],
) -> tuple[RunHandle, RunCheckpointer, dict[str, Any] | None]:
    """Create the run (params, tags, config.toml, command.txt), or reopen `resume_run_id` with the state of
    its newest readable checkpoint."""
    loaded = None
    if resume_run_id:
        _, run = tracker.open_run(resume_run_id)
        directory = Path(run.data.tags.get("checkpoint_dir") or tracker.checkpoint_dir(resume_run_id))
        loaded = checkpoint.load_latest(directory)  # raises before the run is touched if all are corrupt
        for line in loaded.skipped if loaded else []:
            notify(f"checkpoint {line}; using an older one")
        handle = tracker.reopen_run(resume_run_id)
        resumed_at = loaded.state["env_steps"] if loaded else 0
        handle.set_tags(
            {
                **process_identity(),
                "resumed": run.data.tags.get("resumed", "") + f"{resumed_at};",
                PROCESS_DIED: "",
                "error": "",
                **({PARENT_TAG: parent_run_id} if parent_run_id else {}),  # now a child of the sweep resuming it
            }
        )
        if loaded and loaded.state["pending_metrics"]:
            _relog_if_missing(tracker, handle, loaded.state["pending_metrics"])
        flushed = int(run.data.tags.get("checkpoint_step") or 0)
        if flushed > resumed_at:  # resuming from an older checkpoint: the store already has points up to here
            handle.skip_through = flushed
            notify(f"metrics up to env step {flushed} are in the store already; not logged again")
        notify(
            f"resuming run {resume_run_id} at env step {resumed_at}"
            + (f" from {loaded.path}" if loaded else " (no checkpoint: from the start)")
        )
    else:
        tags = {
            "env": cfg.env,
            "scheme": cfg.scheme.name,
            "setting": cfg.setting,
            "seed": str(cfg.seed),
            "budget": cfg.budget,
            "config_hash": cfg.config_hash,
            **process_identity(),
        }
        handle = tracker.start_run(
            experiment_name(cfg.env),
            cfg.run_name,
            tags,
            cfg.flat(),
            parent_run_id,
            flush_every=None,
            note=experiment_note(cfg.env),
        )
        if not tracker.has_view(tracker.experiment_id(experiment_name(cfg.env))):  # probe only when needed
            tracker.share_view(experiment_name(cfg.env), list(probe(cfg.env).objective_names), [])
        directory = tracker.checkpoint_dir(handle.run_id)
        handle.set_tags({"checkpoint_dir": str(directory)})
        try:
            handle.log_text(cfg.to_toml(), "config.toml")
            handle.log_text(command + "\n", "command.txt")
        except BaseException as exc:
            _fail(handle, exc)
            raise
    return handle, RunCheckpointer(cfg.checkpoint, directory, handle), loaded.state if loaded else None


def _finish_run(cfg: RunConfig, handle: RunHandle, ckpt: RunCheckpointer, result: TrainResult) -> RunOutcome:
    handle.log_torch(result.policy_state(), "policy.pt")
    if has_network(result.scheme):
        handle.log_torch(result.scheme.net.state_dict(), "weight_net.pt")
    _log_evaluation(handle, result.evaluation, result.env_steps, "eval_trace.csv")
    handle.log_metrics(
        {
            "perf/wall_seconds": result.wall_seconds,
            "perf/mean_sps": result.mean_sps,  # over every segment of a resumed run
            # this process's peak so far (a sweep worker runs several children one after the other)
            "perf/peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        },
        result.env_steps,
    )
    handle.set_tags({"env_steps": str(result.env_steps)})
    handle.finish("FINISHED")
    checkpoint.remove(ckpt.directory)  # a finished run keeps policy.pt and weight_net.pt; checkpoints can be big
    return RunOutcome(
        handle.run_id,
        cfg.run_name,
        result.env_steps,
        result.episodes,
        result.wall_seconds,
        result.evaluation,
        result.mean_sps,
    )


def _fail(handle: RunHandle, exc: BaseException) -> None:
    """Points after the newest checkpoint are not sent (a resume would log them again); the error is tagged.
    A run whose env worker died is tagged as a process death too: `--resume` and a sweep rerun continue it."""
    handle.drop_pending()
    tags = {"error": f"{type(exc).__name__}: {exc}"}
    if isinstance(exc, EnvWorkerDied):
        exc.run_id = handle.run_id
        tags[PROCESS_DIED] = "true"
    handle.set_tags(tags)
    handle.finish("FAILED")


def _relog_if_missing(tracker: Tracker, handle: RunHandle, points: list[tuple[str, float, int, int]]) -> None:
    """The checkpoint's unsent points, unless the flush after it had reached the store before the crash."""
    key, value, _, step = points[-1]
    if (step, value) not in tracker.metric_history(handle.run_id, key):
        handle.relog(points)


def evaluate_run(
    tracker: Tracker, run_id: str, episodes: int, record: bool = False
) -> tuple[RunConfig, EvalResult, Any]:
    """Load a run's policy (and weight net), evaluate it greedily, log `eval/` metrics to it; with `record`,
    also a GIF of the first episode with the objective counters drawn on it (artifact `eval/episode.gif`)."""
    handle, run = tracker.open_run(run_id)
    cfg = from_toml(tracker.download_text(run_id, "config.toml"))
    probe = make_checked(cfg)  # an engine that cannot start is one line (EnvStartError) before anything loads
    modes = probe.metadata.get("render_modes", [])
    probe.close()
    if record:
        if "rgb_array" not in modes:
            raise ConfigError(
                f"--record: env {cfg.env!r} cannot render frames (render modes: {', '.join(modes) or 'none'})"
            )
    info, scheme, learner = build(cfg)
    learner.load_policy_state(0, tracker.download_torch(run_id, "policy.pt"))
    if has_network(scheme):
        scheme.net.load_state_dict(tracker.download_torch(run_id, "weight_net.pt"))
    evaluation = evaluate(cfg, info, learner, scheme, episodes, record=record)
    step = int(run.data.tags.get("env_steps", cfg.total_steps))
    _log_evaluation(handle, evaluation, step, f"eval/trace_{episodes}ep.csv")
    if record:
        from oprl_cli.recording import episode_gif

        assert evaluation.frames is not None  # evaluate(record=True) records them
        handle.log_bytes(episode_gif(evaluation.frames, evaluation.trace, info.objective_names), "eval/episode.gif")
    return cfg, evaluation, run
