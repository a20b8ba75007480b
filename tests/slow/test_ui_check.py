"""The browser check (oprl_cli/ui_check.py) on a real `mlflow ui` and a real headless Chromium: the link
oprl prints opens the runs view with the sweep, its children and the main objective's column."""

import pytest
from conftest import oprl, tiny_experiments

from oprl_cli.ui_check import BROWSERS, browser, check

pytestmark = pytest.mark.skipif(
    browser() is None, reason=f"no headless browser ({', '.join(BROWSERS)}): apt-get install chromium"
)


def test_the_printed_link_shows_the_sweep_its_children_and_the_main_objective(tmp_path, store):
    path = tiny_experiments(tmp_path / "experiments.toml", seeds=(0,), steps=400)
    args = ["compare", "baselines", "--budget", "tiny", "--only", "main", "--workers", "1"]
    result = oprl(*args, "--tracking-uri", store, "--experiments", str(path))
    assert result.returncode == 0, result.output
    assert "workflowType=machine_learning&viewStateShareKey=oprl" in "".join(result.stdout.split())
    assert check(store, "delivery", None) == []
