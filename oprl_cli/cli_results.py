"""`oprl runs`, `oprl table`, `oprl export`: what the store (or an exported archive) holds, read only; `oprl clauses`
and `oprl solve`: saved buffers refitted, rewards solved exactly."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import typer

from oprl_cli.cli_common import (
    MainObjective,
    TrackingUri,
    app,
    console,
    fail,
    main_override,
    open_tracker,
    print_browse,
    rich_table,
)
from oprl_cli.config import CLAUSES, ConfigError, parse_set
from oprl_cli.names import TableFormat


@app.command()
def runs(
    env: Annotated[str, typer.Option(help="Environment: delivery, doom, or mo:<gymnasium id>.")] = "delivery",
    budget: Annotated[str | None, typer.Option(help="Only runs of this budget.")] = None,
    out: Annotated[
        Path | None, typer.Option(help="Also write the listing and the per-setting summary as markdown.")
    ] = None,
    tracking_uri: TrackingUri = None,
) -> None:
    """List finished runs with their greedy evaluation, read from MLflow (never trains).

    Example: oprl runs --env delivery --budget paper --out results/delivery/paper_runs.md
    """
    from oprl_cli.collect import runs_frame, summary_frame
    from oprl_cli.config import ENV_CHOICES, known_env
    from oprl_cli.registry import probe

    if not known_env(env):
        raise fail(f"unknown env {env!r}; allowed: {ENV_CHOICES}")
    tracker = open_tracker(tracking_uri)
    frame = runs_frame(tracker, env, budget)
    if frame.empty:
        raise fail(f"no finished {env} runs{f' of budget {budget}' if budget else ''} in {tracker.uri}", 1)
    try:
        info = probe(env)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    summary = summary_frame(frame, info.objective_names)
    frame = frame.drop(columns=["config_hash", "start_time"])
    console.print(frame.drop(columns=["run_id"]).to_string(index=False), markup=False, soft_wrap=True)
    console.print(summary.round(2).to_string(index=False), markup=False, soft_wrap=True)
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(
            f"# {env} runs{f' (budget {budget})' if budget else ''}\n\n"
            f"Regenerate: `oprl runs --env {env}{f' --budget {budget}' if budget else ''} --tracking-uri {tracker.uri} --out {out}`\n\n"
            f"## Per setting (greedy evaluation, over seeds)\n\n{summary.round(2).to_markdown(index=False)}\n\n"
            f"## Runs\n\n{frame.to_markdown(index=False)}\n"
        )
        console.print(f"wrote {out}", markup=False)


@app.command()
def table(
    env: Annotated[
        str | None,
        typer.Option(
            help="Environment: delivery, doom, all, or mo:<gymnasium id> \\[default: delivery, or the archive's]."
        ),
    ] = None,
    main: MainObjective = None,
    format: Annotated[TableFormat, typer.Option("--format", help="Table files.")] = "markdown",
    out: Annotated[Path, typer.Option(help="Results folder; tables go to <out>/<env>/.")] = Path("results"),
    budget: Annotated[
        str | None, typer.Option(help="Budget of the runs \\[default: that of the newest sweep, or the archive's].")
    ] = None,
    tracking_uri: TrackingUri = None,
    archive: Annotated[
        list[Path] | None,
        typer.Option(
            help="Read the runs from this `oprl export` file instead of a tracking store (repeatable: the runs "
            "of several archives of one env and budget, e.g. made on two machines; a folder: every *.json.gz "
            "archive in it)."
        ),
    ] = None,
    experiments: Annotated[Path | None, typer.Option(help="Experiments file \\[default: ./experiments.toml].")] = None,
    seeds: Annotated[
        int | None,
        typer.Option(
            min=1, help="Expect seeds 0..N-1, as `oprl compare --seeds N` ran them \\[default: the env's seeds]."
        ),
    ] = None,
    oprl: Annotated[
        str | None,
        typer.Option(
            "--oprl",
            help="delivery: the grid whose runs stand for OP-RL in Tables I-II, the baselines and Figs. 6, e.g. "
            "the ablation grid of a chosen fit \\[default: oprl, the paper's configuration].",
        ),
    ] = None,
) -> None:
    """Regenerate the paper's tables and figures from tracked runs or an exported archive (never trains).

    Examples: oprl table --env delivery --budget paper ·
    oprl table --archive results/reference-quick/delivery/runs.json.gz --out results/reference-quick ·
    oprl table --archive results/paper10/delivery/runs-paper.json.gz --seeds 10 --out results/paper10
    """
    from oprl_cli.archive import Archive
    from oprl_cli.tables import BUILDERS, builder, folder, latest_sweep, write
    from oprl_cli.tables.report import budget_line, without_missing

    if archive and tracking_uri is not None:
        raise fail("--archive and --tracking-uri: give one source of runs, not both")
    try:
        source = Archive(archive) if archive else None
    except ConfigError as exc:
        raise fail(str(exc)) from None
    if source is not None:
        if env not in (None, source.env):
            raise fail(f"--env {env!r}: the archive {source.path} holds runs of {source.env!r} only")
        if budget not in (None, source.budget):
            raise fail(f"--budget {budget!r}: the archive {source.path} holds runs of budget {source.budget!r} only")
        env, budget = source.env, source.budget
    env = env or "delivery"
    envs = list(BUILDERS) if env == "all" else [env]
    if oprl not in (None, "oprl") and envs != ["delivery"]:
        raise fail(f"--oprl {oprl!r}: for --env delivery only (the other envs' tables show every OP-RL grid)")
    try:
        overrides = main_override(env, main)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    for name in envs:
        if builder(name) is None:
            raise fail(f"unknown env {name!r} for tables; allowed: {', '.join(BUILDERS)}, all, mo:<gymnasium id>")
    try:
        from oprl_cli.experiments import check_experiments

        for name in envs:  # the whole experiments file is checked before anything is opened or written
            check_experiments(name, experiments, overrides)
        tracker = source or open_tracker(tracking_uri)
        for name in envs:
            newest = latest_sweep(tracker, name)
            chosen = budget or (newest.data.tags.get("budget", "quick") if newest else "quick")
            target = out / folder(name, overrides)
            chosen_oprl = {"oprl": oprl} if oprl not in (None, "oprl") else {}
            ts = builder(name, overrides)(tracker, chosen, target, experiments, seeds=seeds, **chosen_oprl)
            if seeds is not None:  # the README's Regenerate line repeats it
                ts = dataclasses.replace(ts, flags=f"{ts.flags} --seeds {seeds}")
            if chosen_oprl:
                ts = dataclasses.replace(ts, flags=f"{ts.flags} --oprl {oprl}")
            hidden = 0
            for title, frame in ts.tables.values():
                shown = without_missing(frame)
                hidden += len(frame) - len(shown)
                console.print(rich_table(title, shown))
            missing = [n for n in ts.notes if n.startswith("missing run: ")]
            for note in ts.notes:
                if note not in missing:
                    console.print(f"note: {note}", markup=False)
            if missing:  # a sweep of a few grids misses many runs of the others: named in the README only
                console.print(f"note: {len(missing)} expected runs missing (named in {target}/README.md)", markup=False)
            if hidden:
                console.print(f"({hidden} rows without finished runs at this budget: in the files only)", markup=False)
            console.print(budget_line(name, chosen, experiments), markup=False)
            files = write(ts, target, format)
            console.print(f"wrote {len(files)} files and {len(ts.figures)} figures to {target}/", markup=False)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    if source is None:
        print_browse(tracker, envs)


@app.command()
def export(
    env: Annotated[str, typer.Option(help="Environment: delivery, doom, or mo:<gymnasium id>.")] = "delivery",
    budget: Annotated[str, typer.Option(help="Budget of the runs to export.")] = "quick",
    out: Annotated[
        Path | None, typer.Option(help="Archive file \\[default: results/<env>/runs-<budget>.json.gz].")
    ] = None,
    tracking_uri: TrackingUri = None,
) -> None:
    """Write a compact archive of the FINISHED runs of one env and budget (what `oprl table --archive` reads).

    Example: oprl export --env delivery --budget paper --tracking-uri sqlite:///mlruns-paper/mlflow.db
    """
    from oprl_cli.archive import export as write_archive
    from oprl_cli.tables import folder

    path = out or Path("results", folder(env), f"runs-{budget}.json.gz")
    try:
        tracker = open_tracker(tracking_uri)
        count = write_archive(tracker, env, budget, path)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    size = path.stat().st_size / 1e6
    console.print(f"wrote {count} runs of {env} ({budget} budget) to {path} ({size:.1f} MB)", markup=False)
    console.print(
        f"rebuild the tables from it:  oprl table --archive {path} --out {path.parent.parent}",
        markup=False,
        soft_wrap=True,
    )


@app.command()
def clauses(
    buffer: Annotated[Path, typer.Argument(help="An OP-RL buffer saved by --from-checkpoint (.npz).")],
    env: Annotated[str, typer.Option(help="The env the buffer's run trained on.")] = "delivery",
    from_checkpoint: Annotated[
        Path | None, typer.Option(help="First save BUFFER from this checkpoint of an OP-RL run (ckpt-*.pt).")
    ] = None,
    seeds: Annotated[int, typer.Option(min=1, help="Fresh weight nets per clause setting.")] = 3,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="A scheme.oprl setting of the refit, path=value (repeatable)."),
    ] = None,
    only: Annotated[
        list[str] | None, typer.Option(help=f"Fit only these clause settings (repeatable): {', '.join(CLAUSES)}.")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Also write the table as markdown.")] = None,
) -> None:
    """Refit OP-RL's weight net on one saved buffer with both OP-Pareto clauses, the absolute one only and
    the Pareto-only one only: which clause moves which weight (the controlled test of `balance/probe.py`).
    The refit takes the env's OP-RL settings of experiments.toml, changed by --set.

    Example: oprl clauses results/delivery/buffers/all-fixes-s0.npz --out results/delivery/clauses.md
    """
    from oprl_cli.balance.probe import refit_by_clause, save_buffer
    from oprl_cli.experiments import resolve

    try:
        overrides = dict(parse_set(item) for item in set_ or [])
        if bad := sorted(k for k in overrides if not k.startswith("scheme.oprl.")):
            raise ConfigError(f"--set {bad[0]}: a refit takes scheme.oprl.* settings only")
        if bad := sorted(set(only or []) - set(CLAUSES)):
            raise ConfigError(f"--only {bad[0]}: not a clause setting; allowed: {', '.join(CLAUSES)}")
        cfg = resolve(env, "quick", overrides).scheme.oprl
        if from_checkpoint is not None:
            buffer.parent.mkdir(parents=True, exist_ok=True)
            steps = save_buffer(from_checkpoint, buffer)
            console.print(f"saved the buffer of {from_checkpoint} (env step {steps:,}) to {buffer}", markup=False)
        frame = refit_by_clause(buffer, env, seeds, cfg, only or list(CLAUSES))
    except ConfigError as exc:
        raise fail(str(exc)) from None
    frame = frame.round(3)
    title = f"weights refitted on {buffer} by clause, at the rewarded steps per bin of the env's state feature"
    console.print(rich_table(title, frame))
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        flags = " ".join([f"--env {env}", f"--seeds {seeds}", *(f"--set {s}" for s in set_ or [])])
        flags += "".join(f" --only {c}" for c in only or [])
        out.write_text(f"# {title}\n\n`oprl clauses {buffer} {flags}`\n\n{frame.to_markdown(index=False)}\n")
        console.print(f"wrote {out}", markup=False)


@app.command()
def solve(
    archive: Annotated[
        list[Path] | None,
        typer.Option(help="Put the DQN results of this `oprl export` file beside each reward (repeatable)."),
    ] = None,
    buffer: Annotated[
        list[Path] | None,
        typer.Option(
            help="Also solve OP-RL's rewards on this saved buffer (.npz, repeatable): eq. (9)'s optimum, refits."
        ),
    ] = None,
    budget: Annotated[
        str | None, typer.Option(help="Budget of the grids \\[default: the archive's, or paper].")
    ] = None,
    seeds: Annotated[int | None, typer.Option(min=1, help="Expect the archive's seeds 0..N-1.")] = None,
    refit_seeds: Annotated[int, typer.Option(min=1, help="Fresh weight nets per fit and buffer.")] = 3,
    out: Annotated[Path | None, typer.Option(help="Also write the tables as markdown.")] = None,
) -> None:
    """Solve charging & delivery exactly for each reward (dynamic programming): what the policy that
    maximises each baseline's reward, eq. (9)'s optimum or a refitted weight net does, beside what DQN
    learned (oprl_cli/solved.py). Delivery only: the one env here with an exact solution.

    Example: oprl solve --archive results/paper150/delivery/runs-paper.json.gz --seeds 10
    --buffer results/delivery/buffers/all-fixes-s0.npz --out results/delivery/solved.md
    """
    from oprl_cli.archive import Archive
    from oprl_cli.collect import collect
    from oprl_cli.experiments import expand
    from oprl_cli.solved import fit_configs, solved_frames

    try:
        source = Archive(archive) if archive else None
        if source is not None and source.env != "delivery":
            raise ConfigError(f"--archive {source.path}: holds runs of {source.env!r}; oprl solve solves delivery only")
        if source is not None and budget not in (None, source.budget):
            raise ConfigError(f"--budget {budget!r}: the archive {source.path} holds runs of budget {source.budget!r}")
        budget = source.budget if source is not None else budget or "paper"
        configs = expand("delivery", budget, seeds=1)
        fits = fit_configs([*configs, *expand("delivery", budget, seeds=1, comparison="ablation")])
        col = collect(source, "delivery", budget, seeds=seeds) if source is not None else None
        frame, weights = solved_frames(configs, fits, buffer or [], col, refit_seeds)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    title = "each reward's exact optimal policy on charging & delivery, beside what DQN learned from it"
    console.print(rich_table(title, frame))
    if len(weights):
        console.print(rich_table("eq. (9)'s optimal weights by battery bin", weights))
    if out is not None:
        flags = [*(f"--archive {a}" for a in archive or []), *(f"--buffer {b}" for b in buffer or [])]
        flags += [f"--budget {budget}"] + ([f"--seeds {seeds}"] if seeds else []) + [f"--refit-seeds {refit_seeds}"]
        body = (
            f"# {title}\n\nRegenerate: `oprl solve {' '.join(flags)} --out {out}`\n\n{frame.to_markdown(index=False)}\n"
        )
        if len(weights):
            body += f"\n## eq. (9)'s optimal weights by battery bin\n\n{weights.to_markdown(index=False)}\n"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(body)
        console.print(f"wrote {out}", markup=False)
