"""Shared fixtures: tiny configurations of the real components."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from oprl_cli.experiments import resolve

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = ROOT / "experiments.toml"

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


@pytest.fixture
def store(tmp_path, monkeypatch):
    """A fresh local SQLite MLflow store; returns its tracking URI."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"


def oprl_cli(*args, env=None, timeout=120):
    """The real `oprl` entry point in a subprocess (exit code, stdout and stderr as a user sees them);
    `env` overrides this process's environment (a None value unsets the variable)."""
    return subprocess.run(
        [sys.executable, "-c", "from oprl_cli.cli import main; main()", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={k: v for k, v in {**os.environ, **(env or {})}.items() if v is not None},
        timeout=timeout,
    )


def flat(text: str) -> str:
    """Console output with rich's line wrapping undone."""
    return " ".join(text.split())
