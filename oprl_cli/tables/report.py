"""Rendering (markdown, csv, latex), provenance and the README index of a table set."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from oprl_cli.collect import MISSING, Collected
from oprl_cli.runner import experiment_name
from oprl_cli.tracking import RunSource, compare_view, ui_command


def render(frame: pd.DataFrame, fmt: str) -> str:
    if fmt == "markdown":
        return frame.to_markdown(index=False)
    if fmt == "csv":
        return frame.to_csv(index=False)
    return frame.to_latex(index=False)


@dataclass
class TableSet:
    env: str
    budget: str
    tables: dict[str, tuple[str, pd.DataFrame]]
    """file stem -> (title, table)"""
    figures: dict[str, str]
    """file name -> caption"""
    notes: list[str]
    provenance: dict[str, str]
    flags: str = ""
    """Extra flags of the regenerating command (`--main` of an mo: env)."""
    links: list[str] = field(default_factory=list)
    """The README's section linking, per (grid, setting), MLflow's comparison of the runs behind that row
    (`run_links`)."""


def latest_sweep(tracker: RunSource, env: str, budget: str | None = None, with_children: bool = False) -> Any | None:
    """The newest sweep parent run of `env` (of `budget` if given; with child runs if asked: a rerun that
    skipped every child has none), or None."""
    runs = tracker.search_runs(experiment_name(env))
    parents = {r.data.tags.get("mlflow.parentRunId") for r in runs} if with_children else set()
    sweeps = [
        r
        for r in runs
        if r.data.tags.get("sweep")
        and (budget is None or r.data.tags.get("budget") == budget)
        and (not with_children or r.info.run_id in parents)
    ]
    return max(sweeps, key=lambda r: r.info.start_time) if sweeps else None


def provenance(tracker: RunSource, col: Collected) -> dict[str, str]:
    sweep = latest_sweep(tracker, col.env, col.budget)
    commits = sorted(
        {
            r.data.tags.get("git_commit", "?")
            for r in tracker.search_runs(experiment_name(col.env))
            if r.data.tags.get("budget") == col.budget
        }
    )
    seeds = sorted({int(s) for c in col.cells.values() for s in c.runs["seed"]} if col.cells else set())
    sources = getattr(tracker, "sources", None)  # archives (oprl_cli/archive.py): their tables are reproducible
    exported = ", ".join(at for _, at in sources) if sources else None
    return {
        "tracking store": tracker.uri,
        **({"archive files": files} if (files := getattr(tracker, "files", None)) else {}),
        **({"exported from": "; ".join(f"{store} at {at}" for store, at in sources)} if sources else {}),
        "budget": col.budget,
        "latest sweep run": sweep.info.run_id if sweep else MISSING,
        "git commits of the runs": ", ".join(commits) or MISSING,
        "seeds found": ", ".join(map(str, seeds)) or MISSING,
        "generated": f"from the archive exported at {exported}"
        if exported
        else dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }


def run_links(tracker: RunSource, col: Collected) -> list[str]:
    """The README's section of links, one per (grid, setting) with runs: MLflow's compare view of those runs,
    served by `mlflow ui` on the store they are in (for an archive: the store it was exported from)."""

    experiment_id = tracker.find_experiment(experiment_name(col.env))
    if experiment_id is None:
        return []
    uri = getattr(tracker, "exported_from", tracker.uri)
    lines = []
    for cell in col.cells.values():
        ids = sorted(cell.runs["run_id"]) if len(cell.runs) else []
        if ids:
            lines.append(
                f"- {cell.grid} / {cell.setting} ({len(ids)} runs): [compare]({compare_view(uri, experiment_id, ids)})"
            )
    if not lines:
        return []
    return ["## The runs behind each row", "", f"Serve the store (`{ui_command(uri)}`), then:", "", *lines]


def write(ts: TableSet, out: Path, fmt: str) -> list[Path]:
    """Write the tables in `fmt` and a README.md index with provenance; returns the files."""
    ext = {"markdown": "md", "csv": "csv", "latex": "tex"}[fmt]
    files = []
    for stem, (_, frame) in ts.tables.items():
        path = out / f"{stem}.{ext}"
        path.write_text(render(frame, fmt) + "\n")
        files.append(path)
    source = ts.provenance["tracking store"]
    flag = (
        " ".join(f"--archive {path}" for path in source.removeprefix("archive:").split(", "))
        if source.startswith("archive:")
        else f"--tracking-uri {source}"
    )
    lines = [
        f"# {ts.env}: tables and figures ({ts.budget} budget)",
        "",
        f"Regenerate: `oprl table --env {ts.env}{ts.flags} --budget {ts.budget} --format {fmt} --out {out.parent} {flag}`",
        "",
        "## Provenance",
        "",
    ]
    lines += [f"- {k}: {v}" for k, v in ts.provenance.items()]
    for stem, (title, frame) in ts.tables.items():
        lines += ["", f"## {title}", "", f"File: `{stem}.{ext}`", "", frame.to_markdown(index=False)]
    lines += ["", "## Figures", ""] + [f"- `{name}`: {caption}" for name, caption in ts.figures.items()]
    if ts.links:
        lines += ["", *ts.links]
    lines += ["", "## Notes", ""] + ([f"- {n}" for n in ts.notes] or ["- every expected run was found"])
    readme = out / "README.md"
    readme.write_text("\n".join(lines) + "\n")
    return [*files, readme]


def without_missing(frame: pd.DataFrame) -> pd.DataFrame:
    """The rows of a table without the settings that have no finished run yet (`seeds` "0/N", or 0 in the
    ablation table), for the screen: the files keep every row."""
    if "seeds" not in frame.columns:
        return frame
    seeds = frame["seeds"].astype(str)
    return frame[~(seeds.str.startswith("0/") | (seeds == "0"))]


def budget_line(env: str, budget: str, experiments: Path | None) -> str:
    """What the budget of a table was, in env steps, against the paper's (read from the experiments file,
    without building the env)."""
    from oprl_cli.config import RunConfig
    from oprl_cli.experiments import _env_experiments

    exp = _env_experiments(env, experiments)

    def steps(name: str) -> int:
        return int(exp.budgets[name].get("total_steps", exp.defaults.get("total_steps", RunConfig().total_steps)))

    line = f"budget {budget}: {steps(budget):,} env steps per run, each row the greedy evaluation at its end"
    if budget != "paper" and "paper" in exp.budgets:
        line += f"; the paper budget is {steps('paper'):,} (--budget paper)"
    return line
