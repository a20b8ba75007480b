"""The `oprl` command line: train, eval, bench and the entry point (compare is in cli_sweep.py; runs,
table, export, clauses and solve in cli_results.py; the app, consoles and common options in
cli_common.py). Each command builds a config and calls library code."""

from __future__ import annotations

import contextlib
import shlex
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from oprl_cli.cli_common import (
    MainObjective,
    ProgressLines,
    TrackingUri,
    app,
    console,
    err,
    fail,
    main_override,
    open_tracker,
    parse_weights,
    print_browse,
    rich_table,
)
from oprl_cli.config import ConfigError, parse_set
from oprl_cli.experiments import resolve
from oprl_cli.names import RuleName, SchemeName

try:  # recent Typer vendors its own copy of click
    from typer._click.exceptions import NoArgsIsHelpError, UsageError
except ImportError:  # pragma: no cover
    from click.exceptions import NoArgsIsHelpError, UsageError  # type: ignore[assignment]  # older Typer: click's own


@app.command()
def train(
    env: Annotated[
        str | None, typer.Option(help="Environment: delivery, doom, or mo:<gymnasium id> \\[default: delivery].")
    ] = None,
    main: MainObjective = None,
    scheme: Annotated[
        SchemeName | None, typer.Option(help="Reward scheme (Sec. VI's baselines or OP-RL) \\[default: main].")
    ] = None,
    weights: Annotated[
        str | None, typer.Option(help="fixed: one weight per objective, main first, e.g. 0.7,0.3.")
    ] = None,
    rule: Annotated[
        RuleName | None, typer.Option(help="dynamic: eq10 (delivery), eq11 or eq12 (doom) \\[default: the env's].")
    ] = None,
    delta: Annotated[float | None, typer.Option(help="dynamic: the threshold delta of eqs. (10)-(12).")] = None,
    m: Annotated[float | None, typer.Option("--m", help="dynamic eq12: the kill weight M.")] = None,
    gamma: Annotated[float | None, typer.Option(help="Discount factor in (0, 1].")] = None,
    seed: Annotated[int | None, typer.Option(help="Random seed.")] = None,
    budget: Annotated[
        str | None,
        typer.Option(
            help="Budget from experiments.toml (shipped: quick, medium, paper; delivery also first-look) \\[default: quick]."
        ),
    ] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Override any setting: path=value (repeatable).")
    ] = None,
    resume: Annotated[
        str | None,
        typer.Option(help="Continue this KILLED (or crashed) run from its newest checkpoint, in the same run."),
    ] = None,
    tracking_uri: TrackingUri = None,
    experiments: Annotated[Path | None, typer.Option(help="Experiments file \\[default: ./experiments.toml].")] = None,
) -> None:
    """Train one tracked run and evaluate its greedy policy (Ctrl-C saves a checkpoint; --resume continues).

    Examples: oprl train --env delivery --scheme oprl --budget medium --seed 1 ·
    oprl train --env doom --scheme dynamic --rule eq11 --delta 10 · oprl train --resume RUN_ID
    """
    try:
        tracker = None
        if resume is not None:
            given = {
                "--scheme": scheme, "--weights": weights, "--rule": rule, "--delta": delta, "--m": m,
                "--gamma": gamma, "--seed": seed, "--budget": budget, "--set": set_, "--experiments": experiments,
                "--main": main,
            }  # fmt: skip
            extra = [flag for flag, value in given.items() if value]
            if extra:
                raise ConfigError(f"--resume continues a run with its own settings; drop {', '.join(extra)}")
            from oprl_cli.runner import resume_config

            tracker = open_tracker(tracking_uri)
            cfg = resume_config(tracker, resume, env)
        else:
            overrides: dict[str, Any] = {"scheme.name": scheme or "main", **main_override(env, main)}
            if weights is not None:
                overrides["scheme.weights"] = parse_weights(weights)
            for flag, value in (
                ("scheme.rule", rule),
                ("scheme.delta", delta),
                ("scheme.m", m),
                ("gamma", gamma),
                ("seed", seed),
            ):
                if value is not None:
                    overrides[flag] = value
            overrides.update(parse_set(item) for item in set_ or [])
            cfg = resolve(env or "delivery", budget or "quick", overrides, experiments)
            tracker = open_tracker(tracking_uri)
    except ConfigError as exc:
        raise fail(str(exc)) from None

    from oprl_cli.runner import execute
    from oprl_cli.stops import Diverged, EnvWorkerDied, Interrupted

    command = shlex.join(["oprl", *sys.argv[1:]])
    with _train_progress(cfg.run_name, cfg.total_steps) as (progress, notify):
        try:
            outcome = execute(cfg, tracker, command, progress=progress, resume_run_id=resume, notify=notify)
        except Interrupted as exc:
            again = shlex.join(["oprl", "train", "--resume", exc.run_id or "RUN_ID", "--tracking-uri", tracker.uri])
            raise fail(
                f"{exc.signame} at env step {exc.env_steps}: checkpoint saved, run {exc.run_id} marked KILLED; "
                f"resume with: {again}",
                130,
            ) from None
        except KeyboardInterrupt:
            raise fail(
                "interrupted; the run is marked KILLED (resume from its last checkpoint with --resume)", 130
            ) from None
        except Diverged as exc:
            raise fail(f"{exc}; the run is marked FAILED, its last good checkpoint kept", 1) from None
        except EnvWorkerDied as exc:
            again = shlex.join(["oprl", "train", "--resume", exc.run_id or "RUN_ID", "--tracking-uri", tracker.uri])
            raise fail(
                f"{exc}; run {exc.run_id} marked FAILED, its last checkpoint kept; resume with: {again}", 1
            ) from None
        except ConfigError as exc:
            raise fail(str(exc)) from None
    _summary(cfg, outcome)
    print_browse(tracker, [cfg.env])


@contextlib.contextmanager
def _train_progress(name: str, total: int) -> Iterator[tuple[Callable[[dict[str, Any]], None], Callable[[str], None]]]:
    """(progress, notify) for one run: a live bar on a terminal; otherwise (CI logs, nohup, a pipe) one
    plain line per tenth of the budget, with env steps/s and the main objective."""
    if not console.is_terminal:
        lines = ProgressLines(name, total)
        yield lines.update, lambda message: console.print(message, markup=False, soft_wrap=True)
        return
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("env steps  episodes {task.fields[episodes]}  {task.fields[main_name]} {task.fields[main]:.2f}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=console, transient=False) as bar:
        task = bar.add_task(name, total=total, episodes=0, main=0.0, main_name="main")

        def progress(p: dict[str, Any]) -> None:
            bar.update(task, completed=p["env_steps"], episodes=p["episodes"], main=p["main"], main_name=p["main_name"])

        yield progress, lambda message: bar.console.print(message, markup=False, soft_wrap=True)


def _summary(cfg, outcome) -> None:
    from envs.delivery import ChargingDeliveryEnv
    from oprl_cli.registry import make_env

    table = Table(title=f"{outcome.run_name}  (run {outcome.run_id})", show_header=True)
    table.add_column("greedy evaluation")
    table.add_column("value", justify="right")
    for key, value in outcome.evaluation.metrics.items():
        table.add_row(key, f"{value:.3g}")
    env = make_env(cfg).unwrapped
    if isinstance(env, ChargingDeliveryEnv):  # the env with an exact (DP) solver
        best, _ = env.solve_optimal()
        table.add_row(f"DP optimum ({env.objective_names[0]})", str(best))
    table.add_row("env steps / episodes", f"{outcome.env_steps} / {outcome.episodes}")
    table.add_row("wall time", f"{outcome.wall_seconds:.1f} s ({outcome.mean_sps:.0f} env steps/s)")
    console.print(table)
    trace = outcome.evaluation.trace
    w_cols = [c for c in trace.columns if c.startswith("w_")]
    if w_cols:
        # what the scheme weighted along the greedy episode, at the steps that earned a reward
        earned = trace[[c for c in trace.columns if c.startswith("r_")]].sum(axis=1) > 0
        shown = trace.loc[earned].drop(columns=["episode"]).round(2)
        if len(shown):
            console.print(f"weights at the {len(shown)} rewarded steps of the greedy episode (first 20):")
            console.print(shown.head(20).to_string(index=False), markup=False, soft_wrap=True)


@app.command("eval")
def eval_(
    run_id: Annotated[str, typer.Argument(help="MLflow run id of a finished training run.")],
    episodes: Annotated[int, typer.Option(help="Greedy evaluation episodes (>= 1).")] = 1,
    record: Annotated[
        bool,
        typer.Option("--record", help="Also store a GIF of episode 1 with the counters (artifact eval/episode.gif)."),
    ] = False,
    tracking_uri: TrackingUri = None,
) -> None:
    """Evaluate a run's saved policy greedily and log `eval/` metrics to the same run.

    Example: oprl eval RUN_ID --episodes 20 --record
    """
    if episodes < 1:
        raise fail(f"--episodes {episodes}: must be >= 1")
    from oprl_cli.runner import evaluate_run

    try:
        cfg, evaluation, _ = evaluate_run(open_tracker(tracking_uri), run_id, episodes, record=record)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    table = Table(title=f"{cfg.run_name}  (run {run_id}), {episodes} greedy episode(s)")
    table.add_column("metric")
    table.add_column("mean", justify="right")
    for key, value in evaluation.metrics.items():
        table.add_row(key, f"{value:.3g}")
    console.print(table)
    if record:
        console.print(
            f"recorded episode 1 ({len(evaluation.frames or [])} frames): artifact eval/episode.gif of run {run_id}"
        )


from oprl_cli import cli_sweep  # noqa: E402, F401  (registers compare on `app`, listed after eval)


@app.command()
def bench(
    quick: Annotated[bool, typer.Option("--quick", help="Small sizes: the whole bench in a few minutes.")] = False,
    only: Annotated[
        list[str] | None,
        typer.Option(
            help="Run only this section (repeatable): delivery, population, doom, balancer, tracking, memory, "
            "and sweep (the paper-budget delivery sweep's wall time, ~40+ min: only when named)."
        ),
    ] = None,
    out: Annotated[Path, typer.Option(help="Folder for bench.json and README.md.")] = Path("results/bench"),
    tracking_uri: TrackingUri = None,
) -> None:
    """Measure throughput, scaling and overhead (median of repeats, each against its limit); log them to MLflow.

    Example: oprl bench --quick --only population
    """
    from oprl_cli.bench import OPTIONAL, SECTIONS, metric_key, run, write
    from oprl_cli.bench_base import Sizes

    sections = list(dict.fromkeys(only or SECTIONS))
    for name in sections:
        if name not in SECTIONS + OPTIONAL:
            raise fail(f"--only {name!r}: unknown section; allowed: {', '.join(SECTIONS + OPTIONAL)}")
    tracker = open_tracker(tracking_uri)
    command = shlex.join(["oprl", *sys.argv[1:]])
    sizes = Sizes.quick() if quick else Sizes()
    result = run(sections, sizes, lambda name: console.print(f"bench: {name} ...", markup=False))
    files = write(result, out, command)
    handle = tracker.start_run(
        "oprl-bench",
        f"bench__{'quick' if quick else 'full'}",
        {"kind": "bench"},
        {"sections": ",".join(sections), "quick": quick, **result.machine},
    )
    handle.log_metrics({metric_key(f): f.median for f in result.figures}, 0)
    handle.log_metrics({metric_key(f) + "_ratio": f.ratio for f in result.figures if f.ratio is not None}, 0)
    for path in files:
        handle.log_text(path.read_text(), path.name)
    handle.finish("FINISHED")
    import pandas as pd

    frame = pd.DataFrame([f.row() for f in result.figures])[["figure", "median", "min", "max", "unit", "ratio"]]
    console.print(rich_table("oprl bench (median, min-max of repeats; ratio = median / limit)", frame))
    console.print(f"wrote {', '.join(str(p) for p in files)}; MLflow run {handle.run_id}", markup=False, soft_wrap=True)


from oprl_cli import cli_results  # noqa: E402, F401  (registers runs, table, export on `app`, listed after these)


def main() -> None:
    """Console entry point: usage errors become one line on stderr with exit code 2; an engine that fails
    to start or a store failing mid-command one line with exit code 1."""
    try:  # prog_name: the usage line says `oprl` however the process was started (python -m, a test)
        code = app(standalone_mode=False, prog_name="oprl")
    except NoArgsIsHelpError:
        app(["--help"], standalone_mode=False, prog_name="oprl")
        sys.exit(0)
    except UsageError as exc:
        message = exc.format_message().replace("Value error, ", "")  # Typer's wording for a Literal choice
        err.print(f"error: {message}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(2)
    except typer.Abort:
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except Exception as exc:  # a store or server failing mid-command: one line, no traceback
        from oprl_cli.registry import EnvStartError
        from oprl_cli.tracking import TRACKING_ERRORS

        if isinstance(exc, EnvStartError):  # an engine that fails to start is not bad input: exit 1
            err.print(f"error: {exc}", markup=False, highlight=False, soft_wrap=True)
            sys.exit(1)
        if not isinstance(exc, TRACKING_ERRORS):
            raise
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        err.print(f"error: tracking: {message}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(1)
    sys.exit(code if isinstance(code, int) else 0)
