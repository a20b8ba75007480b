"""`oprl bench` end to end (the slow tier): its cheapest section into a real store (figures recorded, not
asserted: benchmarks measure speed, tests behaviour), and `--only sweep` at its quick size, a real
`oprl compare` in a process of its own into a fresh store, timed once."""

import json

import pytest
from conftest import oprl
from mlflow.tracking import MlflowClient

from oprl_cli.bench_base import Sizes
from oprl_cli.bench_population import bench_sweep


def test_bench_writes_json_markdown_and_an_mlflow_run(tmp_path, store):
    out = tmp_path / "bench"
    result = oprl("bench", "--quick", "--only", "balancer", "--out", str(out), "--tracking-uri", store)
    assert result.returncode == 0, result.output
    data = json.loads((out / "bench.json").read_text())
    names = [f["figure"] for f in data["figures"]]
    assert [n for n in names if n.startswith("OP-Pareto ranking, M = ")] == [
        f"OP-Pareto ranking, M = {m}" for m in (100, 300, 1000, 3000)
    ]
    for figure in data["figures"]:  # measured: the quick sizes' repeats (a fitted exponent: one value)
        assert figure["repeats"] == (1 if "fitted" in figure["figure"] else Sizes.quick().repeats), figure
    fitted = [f for f in data["figures"] if f["figure"].startswith("OP-Pareto ranking: fitted growth")]
    assert len(fitted) == 1 and fitted[0]["unit"] == "k"  # its value is a timing's: growth_exponent is tested below
    assert (
        "## balancer" in (out / "README.md").read_text()
        and "Regenerate: `oprl bench --quick" in (out / "README.md").read_text()
    )
    client = MlflowClient(store)
    (run,) = client.search_runs([client.get_experiment_by_name("oprl-bench").experiment_id])
    assert run.info.status == "FINISHED"
    m300 = next(f for f in data["figures"] if f["figure"] == "OP-Pareto ranking, M = 300")
    assert run.data.metrics["bench/balancer/OP_Pareto_ranking_M_300"] == pytest.approx(
        m300["median"], rel=1e-3, abs=1e-4
    )
    assert {"bench.json", "README.md"} <= {a.path for a in client.list_artifacts(run.info.run_id)}


def test_bench_times_a_whole_sweep_as_oprl_compare_runs_it():
    """2 quick-budget children; only a figure of the 45 paper children carries issue 17's 25-min target.
    The rate counts the env steps the children's runs recorded: the whole budget of both."""
    wall, rate = bench_sweep(Sizes.quick())
    assert wall.unit == "min" and len(wall.values) == 1 and wall.values[0] > 0 and wall.limit_value is None
    assert "2 children, quick budget" in wall.notes and rate.notes == wall.notes
    assert rate.values[0] * wall.values[0] * 60 == pytest.approx(2 * 20_000)
