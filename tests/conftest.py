"""Shared fixtures and helpers: tiny configurations of the real components, the CLI as a user meets it,
MLflow stores. The tiers (tests/README.md): everything under tests/slow/ is marked `slow` here."""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import signal
import socket
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest
import tomli_w

from oprl_cli.experiments import resolve

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = ROOT / "experiments.toml"
SLOW = Path(__file__).resolve().parent / "slow"


def pytest_collection_modifyitems(config, items):
    """The slow tier is a folder: every test under tests/slow/ carries the `slow` marker (`make test` runs
    `-m "not slow"`, `make test-slow` runs `-m slow`)."""
    for item in items:
        if SLOW in Path(item.path).parents:
            item.add_marker(pytest.mark.slow)


# A 3x3 game whose optimum (3 deliveries, found by the DP solver) needs no charging.
TINY_GAME = {
    "delivery.size": 3,
    "delivery.station": [0, 2],
    "delivery.start": [0, 0],
    "delivery.packages": [[2, 2], [0, 0], [2, 0]],
    "delivery.capacity": 30,
    "delivery.charge_amount": 30,
    "delivery.max_ticks": 30,
}


def tiny(**overrides):
    """A resolved config on the tiny game with a small budget."""
    base = {
        **TINY_GAME,
        "total_steps": 3000,
        "dqn.learning_starts": 300,
        "dqn.exploration_fraction": 0.3,
        "log_interval": 500,
    }
    return resolve("delivery", "quick", {**base, **overrides}, EXPERIMENTS)


TINY_DEFAULTS = {
    "delivery.size": 3,
    "delivery.station": [0, 2],
    "delivery.packages": [[2, 2], [0, 0], [2, 0]],
    "delivery.capacity": 30,
    "delivery.charge_amount": 30,
    "delivery.max_ticks": 30,
    "dqn.learning_starts": 100,
    "log_interval": 200,
    "scheme.oprl.capacity": 12,
    "scheme.oprl.retain": 6,
    "scheme.oprl.weight_updates": 10,
}


def tiny_experiments(path, seeds=(0,), steps=500, extra_grids=None):
    """The real experiments.toml grids on the tiny game with a `tiny` budget, written to `path`."""
    data = tomllib.loads(EXPERIMENTS.read_text())
    data["delivery"]["seeds"] = list(seeds)
    data["delivery"]["defaults"] = TINY_DEFAULTS
    data["delivery"]["budgets"]["tiny"] = {"total_steps": steps}
    data["delivery"]["grids"].update(extra_grids or {})
    path.write_text(tomli_w.dumps(data))
    return path


# The tiny OP-RL run of the fault tests: a checkpoint every 500 env steps.
TINY_OPRL = [f"{k}={v}".replace(" ", "") for k, v in TINY_GAME.items()] + [
    "total_steps=3000",
    "dqn.learning_starts=200",
    "log_interval=500",
    "scheme.oprl.capacity=20",
    "scheme.oprl.retain=10",
    "scheme.oprl.weight_updates=20",
    "checkpoint.every_steps=500",
]


def train_cmd(store, *extra):
    """`oprl train` of the tiny OP-RL config; `extra` last, so that its --set items win."""
    args = ["train", "--scheme", "oprl", "--tracking-uri", store, "--experiments", str(EXPERIMENTS)]
    for item in TINY_OPRL:
        args += ["--set", item]
    return [*args, *extra]


def all_runs(store, env="oprl-delivery"):
    """A client of `store` and the runs of `env`'s experiment (none if it does not exist)."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(store)
    exp = client.get_experiment_by_name(env)
    return client, ([] if exp is None else client.search_runs([exp.experiment_id]))


def children_of(tmp_path, grids, seeds=(0, 1), extra_grids=None):
    """The sweep children of `grids` on the tiny game (tiny_experiments in tmp_path), as run_sweep takes them."""
    from oprl_cli.experiments import expand
    from oprl_cli.sweep import Child

    path = tiny_experiments(tmp_path / "experiments.toml", seeds=seeds, extra_grids=extra_grids)
    return [Child(g, c) for g, c in expand("delivery", "tiny", only=grids, experiments=path)]


def child_runs(store):
    """A client of `store` and its delivery child runs (those with a config hash), by run name."""
    client, runs = all_runs(store)
    return client, {r.info.run_name: r for r in runs if "config_hash" in r.data.tags}


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """The paper's grids on the tiny game, one seed, swept through the CLI into a fresh store, exporting
    its archive as children finish (tmp/runs-tiny.json.gz; what it printed in tmp/compare.log)."""
    tmp = tmp_path_factory.mktemp("swept")
    path = tiny_experiments(tmp / "experiments.toml", seeds=(0,), steps=400)
    store = store_uri(tmp / "mlruns")
    args = [
        "compare",
        "baselines",
        "--budget",
        "tiny",
        "--workers",
        "2",
        "--tracking-uri",
        store,
        "--experiments",
        str(path),
        "--export",
        str(tmp / "runs-tiny.json.gz"),
    ]
    result = oprl(*args)
    assert result.returncode == 0, result.output
    (tmp / "compare.log").write_text(result.output)
    return tmp, path, store


# MO-Gymnasium envs at a tiny budget (an experiments.toml of budgets only: the grids are the default ones).
DST, RG = "mo:deep-sea-treasure-v0", "mo:resource-gathering-v0"
MO_TINY = """
["mo:deep-sea-treasure-v0".budgets.tiny]
total_steps = 2_000
log_interval = 500
"dqn.learning_starts" = 200
"scheme.oprl.capacity" = 12
"scheme.oprl.retain" = 6
"scheme.oprl.weight_updates" = 10

["mo:resource-gathering-v0".budgets.tiny]
total_steps = 2_000
log_interval = 500
eval_episodes = 3
"dqn.learning_starts" = 200
"scheme.oprl.capacity" = 12
"scheme.oprl.retain" = 6
"scheme.oprl.weight_updates" = 10
"""


@pytest.fixture
def mo_experiments(tmp_path):
    """The tiny budgets of the MO-Gymnasium envs (MO_TINY), written to tmp_path."""
    path = tmp_path / "experiments.toml"
    path.write_text(MO_TINY)
    return path


# --- MLflow stores -------------------------------------------------------------------------------------------


def store_uri(folder: Path) -> str:
    """The tracking URI of a local SQLite store in `folder` (as `oprl` makes one under ./mlruns/)."""
    return f"sqlite:///{folder / 'mlflow.db'}"


@pytest.fixture(scope="session")
def migrated_store(tmp_path_factory) -> Path:
    """An empty SQLite store with MLflow's schema migrations done, made once per session (per xdist worker):
    a new store pays ~5.6 s of migrations, a copy of this one ~0.1 s (MLflow's own suite does the same)."""
    from oprl_cli.tracking import Tracker

    folder = tmp_path_factory.mktemp("migrated-store")
    Tracker(store_uri(folder))
    return folder / "mlflow.db"


@pytest.fixture
def store(tmp_path, monkeypatch, migrated_store):
    """A local SQLite MLflow store of this test, already migrated (a copy of `migrated_store`), under
    tmp_path/mlruns/; its tracking URI. A test that asserts that nothing was written, or that races
    processes on a new store, makes its own URI with `fresh_store` instead."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    folder = tmp_path / "mlruns"
    folder.mkdir()
    shutil.copyfile(migrated_store, folder / "mlflow.db")
    return store_uri(folder)


@pytest.fixture
def fresh_store(tmp_path, monkeypatch):
    """The URI of a store that does not exist yet (tmp_path/mlruns/ is absent until something creates it)."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return store_uri(tmp_path / "mlruns")


# --- the command line ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Ran:
    """What a user sees of one `oprl` command: its exit code, stdout and stderr."""

    returncode: int
    stdout: str
    stderr: str

    @property
    def output(self) -> str:
        """Both streams, for an assertion's message."""
        return self.stdout + self.stderr


@contextlib.contextmanager
def _environment(overrides: dict[str, str | None] | None):
    """os.environ with `overrides` applied (None unsets a variable), restored afterwards."""
    saved = dict(os.environ)
    try:
        for key, value in (overrides or {}).items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


def oprl(*args: str, env: dict[str, str | None] | None = None) -> Ran:
    """`oprl ARGS` in this process, through the console entry point itself (`oprl_cli.cli.main`: its
    one-line errors and exit codes, sys.argv as the command line a run records); `env` overrides the
    environment for the command (a None value unsets a variable). What a command changes of the process
    (signal handlers, torch's threads, the environment) is put back afterwards."""
    import torch

    from oprl_cli.cli import main

    out, err = io.StringIO(), io.StringIO()
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    threads, argv = torch.get_num_threads(), sys.argv
    code: int | str | None = 0
    try:
        sys.argv = ["oprl", *args]
        with _environment(env), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main()
            except SystemExit as exc:
                code = exc.code
    finally:
        sys.argv = argv
        torch.set_num_threads(threads)
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    returncode = code if isinstance(code, int) else (0 if code is None else 1)
    return Ran(returncode, out.getvalue(), err.getvalue())


def oprl_process(*args: str, env: dict[str, str | None] | None = None, timeout: float = 120) -> Ran:
    """The real `oprl` entry point in a subprocess, for tests where the process boundary is the point
    (signals, kill -9, a missing optional package, the console script); `env` as for `oprl`."""
    proc = subprocess.run(
        [sys.executable, "-c", "from oprl_cli.cli import main; main()", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={k: v for k, v in {**os.environ, **(env or {})}.items() if v is not None},
        timeout=timeout,
    )
    return Ran(proc.returncode, proc.stdout, proc.stderr)


def one_line_error(result: Ran, code: int = 2) -> str:
    """The single stderr line of a refused command (exit `code`, no traceback, nothing else said); the line."""
    assert result.returncode == code, (result.returncode, result.stderr, result.stdout)
    assert "Traceback" not in result.stderr + result.stdout, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]


def free_port() -> int:
    """A TCP port on loopback that nothing listens on now (for a server to start on, or to find refused)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def flat(text: str) -> str:
    """Console output with rich's line wrapping undone."""
    return " ".join(text.split())
