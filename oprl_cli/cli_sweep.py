"""`oprl compare`: one tracked sweep of child runs (the paper's grids or OP-RL's ablation) in a backend,
with its live view (SweepDisplay); `--export` keeps an archive of the store's finished runs current as
children finish (oprl_cli/archive.py), so a sweep that spans machines loses only its running children."""

from __future__ import annotations

import contextlib
import shlex
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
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
    print_browse,
)
from oprl_cli.config import ConfigError
from oprl_cli.names import Backend, Comparison


class SweepDisplay:
    """One live view: overall progress, and per running child its env steps and main objective. When
    stdout is not a terminal (nohup, CI logs, a pipe; `plain`), plain lines instead: each child's tenths
    of its budget as `oprl train` prints them, and one line per child that ends or is skipped."""

    def __init__(self, total: int, plain: bool = False):
        self.progress = Progress(
            TextColumn("[bold]sweep"), BarColumn(), MofNCompleteColumn(), TextColumn("children"), TimeElapsedColumn()
        )
        self.task = self.progress.add_task("sweep", total=total)
        self.running: dict[str, dict[str, Any]] = {}
        self.total, self.done = total, 0
        self.lines: dict[str, ProgressLines] | None = {} if plain else None

    @property
    def plain(self) -> bool:
        """Plain progress lines (no live display): what `oprl compare` decides from the terminal."""
        return self.lines is not None

    def on_event(self, event: dict[str, Any]) -> None:
        name, kind = event["run"], event["kind"]
        if kind == "start":
            self.running[name] = {"env_steps": 0, "total_steps": event["total_steps"], "main": 0.0, "main_name": "main"}
            if self.lines is not None:
                self.lines[name] = ProgressLines(name, event["total_steps"])
        elif kind == "progress" and name in self.running:
            self.running[name].update({k: event[k] for k in ("env_steps", "total_steps", "main", "main_name")})
            if self.lines is not None and name in self.lines:
                self.lines[name].update(event)
        elif kind in ("end", "skipped"):
            self.running.pop(name, None)
            self.progress.advance(self.task)
            self.done += 1
            if self.lines is not None:
                self.lines.pop(name, None)
                what = event.get("status", "") if kind == "end" else "skipped (already finished or running)"
                console.print(f"[{self.done}/{self.total} children] {name}: {what}", markup=False, soft_wrap=True)

    def __rich__(self) -> Any:
        from rich.console import Group

        if not self.running:
            return self.progress
        table = Table(show_header=True, header_style="bold", box=None)
        for col in ("running child", "env steps", "main objective (last 20 episodes)"):
            table.add_column(col)
        for name, r in sorted(self.running.items()):
            table.add_row(name, f"{r['env_steps']:,} / {r['total_steps']:,}", f"{r['main_name']} {r['main']:.2f}")
        return Group(self.progress, table)


@app.command()
def compare(
    what: Annotated[
        Comparison,
        typer.Argument(help="What to compare: baselines (the paper's grids) or ablation (OP-RL's fixes, issue 16)."),
    ],
    env: Annotated[str, typer.Option(help="Environment: delivery, doom, or mo:<gymnasium id>.")] = "delivery",
    main: MainObjective = None,
    seeds: Annotated[
        int | None, typer.Option(help="Use seeds 0..N-1 \\[default: the env's seeds in experiments.toml].")
    ] = None,
    seed: Annotated[
        list[int] | None,
        typer.Option(
            help="Run only this seed (repeatable; instead of --seeds), e.g. a third seed whose first two live in "
            "another store or an archive."
        ),
    ] = None,
    budget: Annotated[
        str,
        typer.Option(help="Budget from experiments.toml (shipped: quick, medium, paper; delivery also first-look)."),
    ] = "quick",
    only: Annotated[
        list[str] | None, typer.Option(help="Run only this grid, or GRID:SETTING for one of its settings (repeatable).")
    ] = None,
    workers: Annotated[
        int | None, typer.Option(help="local backend: parallel child runs \\[default: usable cores].")
    ] = None,
    backend: Annotated[Backend, typer.Option(help="Where children run: local (process pool) or ray.")] = "local",
    ray_address: Annotated[
        str | None,
        typer.Option(
            envvar="RAY_ADDRESS", help="ray: HOST:PORT of a running cluster's head \\[default: start a local runtime]."
        ),
    ] = None,
    cpus_per_child: Annotated[float, typer.Option(help="ray: CPUs reserved for each child run.")] = 1.0,
    population: Annotated[
        int,
        typer.Option(
            help="Most children trained together in one process as a population (DQN on vector observations; "
            "A2C/Doom children always run alone); 1 = every child alone.",
            show_default=True,
        ),
    ] = 64,
    tracking_uri: TrackingUri = None,
    experiments: Annotated[Path | None, typer.Option(help="Experiments file \\[default: ./experiments.toml].")] = None,
    export: Annotated[
        Path | None,
        typer.Option(
            "--export",
            help="Rewrite this archive (FILE.json.gz, as `oprl export` writes it) of the store's FINISHED runs of "
            "this env and budget as children finish: commit it as the sweep goes.",
        ),
    ] = None,
) -> None:
    """Run the paper's baseline grid (or OP-RL's ablation) as one tracked sweep of child runs, in parallel.

    Examples: oprl compare baselines --env delivery --budget paper --workers 2 ·
    oprl compare ablation --budget medium --only before-fixes --only all-fixes
    """
    from rich.live import Live

    from oprl_cli.archive import LiveExport
    from oprl_cli.backends import LocalBackend, RayBackend
    from oprl_cli.experiments import expand
    from oprl_cli.sweep import Child, run_sweep

    if workers is not None and workers < 1:
        raise fail(f"--workers {workers}: must be >= 1")
    if population < 1:
        raise fail(f"--population {population}: must be >= 1")
    if export is not None and not export.name.endswith(".json.gz"):
        raise fail(f"--export {export}: an archive's name ends in .json.gz (what `oprl table --archive FOLDER` reads)")
    if backend == "ray" and workers is not None:
        raise fail("--workers is for the local backend; with --backend ray set --cpus-per-child")
    try:
        overrides = main_override(env, main)
        children = [
            Child(grid, cfg) for grid, cfg in expand(env, budget, seeds, only, experiments, overrides, what, seed)
        ]
        tracker = open_tracker(tracking_uri)
        runner = RayBackend(ray_address, cpus_per_child, tracker.uri) if backend == "ray" else LocalBackend(workers)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    display = SweepDisplay(len(children), plain=not console.is_terminal)
    command = shlex.join(["oprl", *sys.argv[1:]])
    where = f"Ray ({runner.info['ray_address']}, {runner.info['ray_nodes']} node(s))" if backend == "ray" else "local"
    console.print(
        f"{len(children)} child runs of {env} ({budget} budget) on {runner.workers} worker(s), {where}", markup=False
    )
    live_export = None if export is None else LiveExport(tracker, env, budget, export, _say(console), _say(err))

    def on_event(event: dict[str, Any]) -> None:
        display.on_event(event)
        if live_export is not None:
            live_export.on_event(event)

    import signal

    def terminate(signum, frame):  # `kill DRIVER_PID` stops the sweep like Ctrl-C does
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, terminate)
    # Ctrl-C / `kill -INT` stop the sweep even when started where SIGINT is ignored (a background job)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        live = None if display.plain else Live(display, console=console, refresh_per_second=4, transient=False)
        with live or contextlib.nullcontext():
            result = run_sweep(what, env, budget, children, tracker, runner, command, on_event, population)
    except KeyboardInterrupt:
        if live_export is not None and live_export.stale:
            live_export.flush()
        raise fail(
            "interrupted: running children saved a checkpoint and are KILLED, the sweep run too; "
            f"rerun the same command to resume them: {command}",
            130,
        ) from None
    finally:
        runner.close()
    counts = {s: sum(r.status == s for r in result.results) for s in ("FINISHED", "SKIPPED", "FAILED", "KILLED")}
    if live_export is not None and counts["FINISHED"]:  # once more, with the sweep run closed
        live_export.flush()
    resumed = sum(r.status == "FINISHED" and r.resumed for r in result.results)
    console.print(
        f"sweep run {result.parent_run_id}: {counts['FINISHED']} finished ({resumed} of them resumed), "
        f"{counts['SKIPPED']} skipped (already finished or running), {counts['FAILED']} failed, "
        f"{counts['KILLED']} killed in {result.wall_seconds:.0f} s",
        markup=False,
    )
    for r in result.failed:
        err.print(f"failed: {r.run_name}: {r.error}", markup=False, highlight=False, soft_wrap=True)
    print_browse(tracker, [env])
    if result.failed or counts["KILLED"]:
        raise typer.Exit(1)


def _say(where: Any) -> Any:
    """One plain line on `where` (the console, or stderr for a failure)."""
    return lambda line: where.print(line, markup=False, soft_wrap=True)
