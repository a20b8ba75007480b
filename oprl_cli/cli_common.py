"""What every `oprl` command shares: the Typer app, the consoles, the common options, one-line errors.

cli.py (train, eval, bench, the entry point), cli_sweep.py (compare) and cli_results.py (runs, table, export,
clauses, solve) add their commands to `app`; each imports this module, none imports another's commands
except cli.py, which imports cli_sweep and cli_results so that their commands are registered."""

from __future__ import annotations

import os
import sys
import time
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from oprl_cli.config import ConfigError

if TYPE_CHECKING:
    from oprl_cli.tracking import Tracker

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="OP-RL: learn state-dependent weights of auxiliary rewards; train, compare, tabulate.",
)
# Into a log or a pipe (`make run | tee`, nohup) rich would wrap the tables at 80 columns; a file's
# lines can be as long as a table needs. A terminal (or COLUMNS) keeps its own width.
console = Console(width=None if sys.stdout.isatty() or "COLUMNS" in os.environ else 160)
err = Console(stderr=True)

MainObjective = Annotated[
    str | None,
    typer.Option(
        "--main",
        help="mo:<id> envs: the main objective, by name or index \\[default: 0]; the others are auxiliaries.",
    ),
]
TrackingUri = Annotated[
    str | None,
    typer.Option(
        "--tracking-uri",
        envvar="MLFLOW_TRACKING_URI",
        help="MLflow tracking URI \\[default: sqlite store under ./mlruns/].",
    ),
]


def fail(message: str, code: int = 2) -> typer.Exit:
    """One line on stderr, no traceback."""
    err.print(f"error: {message}", markup=False, highlight=False, soft_wrap=True)
    return typer.Exit(code)


def main_override(env: str | None, main: str | None) -> dict[str, Any]:
    """`--main` as the `mo.main` setting; only mo: envs have a choice (the paper fixes delivery's and doom's)."""
    from envs.mo import is_mo

    if main is None:
        return {}
    if not is_mo(env or ""):
        raise ConfigError(
            f"--main {main!r} is for mo:<gymnasium id> envs; {env or 'delivery'}'s main objective is fixed (objective 0)"
        )
    return {"mo.main": main}


def parse_weights(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(part) for part in text.split(","))
    except ValueError:
        raise ConfigError(f"--weights {text!r}: expected comma-separated numbers, e.g. 0.7,0.3") from None


class ProgressLines:
    """One line each time a run passes another `1 / parts` of its budget (a resumed run starts where it was)."""

    def __init__(self, name: str, total: int, parts: int = 10):
        self.name, self.total, self.parts = name, total, parts
        self.start: tuple[float, int] | None = None
        self.printed = 0

    def update(self, p: dict[str, Any]) -> None:
        steps, now = p["env_steps"], time.monotonic()
        if self.start is None:
            self.start, self.printed = (now, steps), steps * self.parts // self.total
        part = steps * self.parts // self.total
        if part <= self.printed:
            return
        self.printed = part
        elapsed = now - self.start[0]
        rate = (steps - self.start[1]) / elapsed if elapsed > 0 else float("nan")
        console.print(
            f"{self.name}: {steps:,}/{self.total:,} env steps ({100 * steps // self.total}%), {rate:,.0f} env steps/s, "
            f"{p['episodes']:,} episodes, {p['main_name']} {p['main']:.2f} (last 20 episodes), {elapsed:.0f} s",
            markup=False,
            soft_wrap=True,
        )


def open_tracker(uri: str | None) -> Tracker:
    """The store or server of `--tracking-uri`; one line and exit 2 when it cannot be opened."""
    from oprl_cli.tracking import Tracker

    try:
        return Tracker(uri)
    except ConfigError as exc:
        raise fail(str(exc)) from None


def rich_table(title: str, frame) -> Table:
    from rich.markup import escape

    table = Table(title=escape(title), title_justify="left", show_lines=False)
    for col in frame.columns:
        table.add_column(str(col), overflow="fold")
    for row in frame.itertuples(index=False):
        table.add_row(*(str(v) for v in row))
    return table


def print_browse(tracker: Any, envs: list[str]) -> None:
    """The command that serves the store and, per env, the link that opens its runs in MLflow's
    model-training view (MLflow 3 otherwise opens an experiment on its GenAI pages)."""
    from oprl_cli.runner import experiment_name
    from oprl_cli.tracking import runs_view, ui_command

    console.print(f"browse the runs:  {ui_command(tracker.uri)}", markup=False, soft_wrap=True)
    for env in envs:
        experiment_id = tracker.find_experiment(experiment_name(env))
        if experiment_id is not None:
            link = runs_view(tracker.uri, experiment_id, tracker.has_view(experiment_id))
            console.print(f"  then open ({env}): {link}", markup=False, soft_wrap=True)
