"""One tracked run: create the MLflow run, train, save artifacts, evaluate, end with a status.

The CLI's `train` and (later) every sweep child go through `execute`, so a run looks the same in
the store however it was started.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from oprl_cli.balance import has_network
from oprl_cli.config import ConfigError, RunConfig, from_toml
from oprl_cli.registry import make_env
from oprl_cli.tracking import RunHandle, Tracker
from oprl_cli.trainer import EvalResult, ProgressFn, build, evaluate, train


def experiment_name(env: str) -> str:
    return f"oprl-{env}"


@dataclass
class RunOutcome:
    run_id: str
    run_name: str
    env_steps: int
    episodes: int
    wall_seconds: float
    evaluation: EvalResult


def _log_evaluation(handle: RunHandle, evaluation: EvalResult, step: int, trace_path: str) -> None:
    handle.log_metrics(evaluation.metrics, step)
    handle.log_text(evaluation.trace.to_csv(index=False), trace_path)
    handle.flush()


def execute(
    cfg: RunConfig,
    tracker: Tracker,
    command: str,
    parent_run_id: str | None = None,
    progress: ProgressFn | None = None,
) -> RunOutcome:
    """Train `cfg` as one MLflow run; the run ends FINISHED, FAILED (error tagged) or KILLED."""
    tags = {
        "env": cfg.env,
        "scheme": cfg.scheme.name,
        "setting": cfg.setting,
        "seed": str(cfg.seed),
        "budget": cfg.budget,
        "config_hash": cfg.config_hash,
    }
    handle = tracker.start_run(experiment_name(cfg.env), cfg.run_name, tags, cfg.flat(), parent_run_id)
    try:
        handle.log_text(cfg.to_toml(), "config.toml")
        handle.log_text(command + "\n", "command.txt")
        result = train(cfg, handle.log_metrics, progress)
        handle.log_torch(result.learner.policy_state(), "policy.pt")
        if has_network(result.scheme):
            handle.log_torch(result.scheme.net.state_dict(), "weight_net.pt")
        _log_evaluation(handle, result.evaluation, result.env_steps, "eval_trace.csv")
        handle.log_metrics(
            {"perf/wall_seconds": result.wall_seconds, "perf/mean_sps": result.env_steps / result.wall_seconds},
            result.env_steps,
        )
        handle.set_tags({"env_steps": str(result.env_steps)})
        handle.finish("FINISHED")
    except KeyboardInterrupt:
        handle.finish("KILLED")
        raise
    except BaseException as exc:
        handle.set_tags({"error": f"{type(exc).__name__}: {exc}"})
        handle.finish("FAILED")
        raise
    return RunOutcome(
        handle.run_id, cfg.run_name, result.env_steps, result.episodes, result.wall_seconds, result.evaluation
    )


def evaluate_run(
    tracker: Tracker, run_id: str, episodes: int, record: bool = False
) -> tuple[RunConfig, EvalResult, Any]:
    """Load a run's policy (and weight net), evaluate it greedily, log `eval/` metrics to it; with `record`,
    also a GIF of the first episode with the objective counters drawn on it (artifact `eval/episode.gif`)."""
    handle, run = tracker.open_run(run_id)
    cfg = from_toml(tracker.download_text(run_id, "config.toml"))
    if record:
        probe = make_env(cfg)
        modes = probe.metadata.get("render_modes", [])
        probe.close()
        if "rgb_array" not in modes:
            raise ConfigError(
                f"--record: env {cfg.env!r} cannot render frames (render modes: {', '.join(modes) or 'none'})"
            )
    info, scheme, learner = build(cfg)
    learner.load_policy_state(tracker.download_torch(run_id, "policy.pt"))
    if has_network(scheme):
        scheme.net.load_state_dict(tracker.download_torch(run_id, "weight_net.pt"))
    evaluation = evaluate(cfg, info, learner, scheme, episodes, record=record)
    step = int(run.data.tags.get("env_steps", cfg.total_steps))
    _log_evaluation(handle, evaluation, step, f"eval/trace_{episodes}ep.csv")
    if record:
        from oprl_cli.recording import episode_gif

        handle.log_bytes(episode_gif(evaluation.frames, evaluation.trace, info.objective_names), "eval/episode.gif")
    return cfg, evaluation, run
