"""The longest CLI journeys at tiny budgets, each a sweep and then what is read from it (~45 s apiece on
2 cores, so the slow tier). They run only here: the fast tier still sweeps and tabulates through the CLI
(tests/test_tables.py, test_sweep.py, test_mo.py), but not the LaTeX format, the ablation table, the
population against its lone members or deep-sea-treasure's table:
- `oprl table` in each format on the tiny sweep of the paper's grids (`swept`, tests/conftest.py), then
  `oprl compare ablation` into the same store and its ablation table with the balancer figures;
- a population sweep against the same children each alone;
- `oprl compare baselines` and `oprl table` of an MO-Gymnasium env (deep-sea-treasure)."""

import re

import mlflow
import numpy as np
import pytest
from conftest import DST, child_runs, children_of, flat, oprl, store_uri
from mlflow.tracking import MlflowClient

from oprl_cli.backends import LocalBackend
from oprl_cli.collect import MISSING
from oprl_cli.config import ConfigError
from oprl_cli.sweep import run_sweep
from oprl_cli.tables import delivery_tables
from oprl_cli.tracking import Tracker


@pytest.mark.xdist_group("sweep-to-table")  # the module fixture `swept`: one worker builds it
def test_table_cli_writes_results_in_each_format(swept, tmp_path):
    _, path, store = swept
    for fmt, ext in (("markdown", "md"), ("latex", "tex")):
        result = oprl(
            "table", "--format", fmt, "--out", str(tmp_path), "--tracking-uri", store, "--experiments", str(path)
        )
        assert result.returncode == 0, result.output
        assert (tmp_path / "delivery" / f"table1.{ext}").exists()
    assert "Table I" in result.stdout and "Table II" in result.stdout and "wrote 4 files and 5 figures" in result.stdout
    words = flat(result.stdout)
    assert "budget tiny: 400 env steps per run" in words and "the paper budget is 400,000 (--budget paper)" in words
    assert "exact optimum (DP)" in (tmp_path / "delivery" / "table1.tex").read_text()


@pytest.mark.xdist_group("sweep-to-table")  # the module fixture `swept`: one worker builds it
def test_an_ablation_sweep_shows_as_the_ablation_table_with_the_balancers_figure(swept, tmp_path):
    _, path, store = swept
    argv = ["compare", "ablation", "--budget", "tiny", "--only", "before-fixes", "--workers", "1"]
    result = oprl(*argv, "--tracking-uri", store, "--experiments", str(path))
    assert result.returncode == 0, result.output
    assert "1 finished (0 of them resumed), 0 skipped" in " ".join(result.stdout.split())
    # not a terminal: plain lines, the child's tenths of its budget and its end, no live display
    name = "delivery__oprl-before-fixes__M12-K6__s0"
    assert f"{name}: 400/400 env steps (100%)" in result.stdout, result.stdout
    assert f"[1/1 children] {name}: FINISHED" in result.stdout and "━" not in result.stdout
    ts = delivery_tables(Tracker(store), "tiny", tmp_path, path)
    table = ts.tables["ablation"][1].set_index("configuration")
    assert table.index.tolist() == [
        "before-fixes",
        "policy-waits",
        "discount-ticks",
        "tight-bounds",
        "refit",
        "all-but-refit",
        "all-fixes",
        "warm-decay",
        "logit-bound",
        "absolute-clause",
        "pareto-only-clause",
        "lbfgs",
        "lbfgs-evals",
        "lbfgs-restarts",
        "the paper (Table II)",
    ]
    # all-fixes is the baselines' OP-RL grid: its run is the one the baseline sweep made
    assert table["seeds"].tolist() == [1, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0, MISSING]
    # each WeightUpdate logged its fit's gap to eq. (9)'s convex reference: a share of them in [0, 1]
    share = table.loc["all-fixes", "fits within 2% of eq. (9)'s optimum"]
    assert (
        0 <= float(share) <= 1 and table.loc["the paper (Table II)", "fits within 2% of eq. (9)'s optimum"] == MISSING
    )
    # the paper's row, from Table II's trajectory: 11 deliveries, 5 charges, w_c 0.98, 0.94, 0.92, 0.86 at
    # its charges with battery 5, 7, 5, 8 (the fifth, 0.78 at battery 15, is neither low nor full: all five
    # average 0.90)
    paper = table.loc["the paper (Table II)"]
    assert (paper["deliveries"], paper["charges"], paper["w_c at charges, battery <= 9"]) == ("11", "5", "0.92")
    assert paper["w_c at charges"] == "0.90"
    assert paper["w_c at charges, full battery"] == MISSING and paper["largest logit gap"] == MISSING
    assert (
        table.loc["before-fixes", "largest logit gap"] != MISSING and table.loc["policy-waits", "deliveries"] == MISSING
    )
    assert "missing run: delivery__oprl-tight-bounds__M12-K6__s0 (ablation grid tight-bounds)" in ts.notes
    assert (tmp_path / "balancer.png").stat().st_size > 10_000 and "before-fixes" in ts.figures["balancer.png"]
    # both runs logged each clause's contrasts: one row of the clauses figure each, the run that the oprl
    # and all-fixes grids share drawn once
    assert (tmp_path / "clauses.png").stat().st_size > 10_000
    assert (
        "(seed 0 of oprl, before-fixes)" in ts.figures["clauses.png"] and "all-fixes" not in ts.figures["clauses.png"]
    )
    # --oprl: an ablation grid's runs stand for OP-RL in Tables I-II and the baselines (a chosen fit's)
    chosen = delivery_tables(Tracker(store), "tiny", tmp_path / "chosen", path, oprl="before-fixes")
    assert name in chosen.tables["table2"][0]
    assert chosen.tables["baselines"][1].query("scheme == 'oprl'")["seeds"].tolist() == ["1/1"]
    assert ts.tables["table2"][0] != chosen.tables["table2"][0]
    for grid, needle in (
        ("magic", "--oprl 'magic': no such ablation grid; allowed: oprl, absolute-clause, all-but-refit,"),
        ("policy-waits", "--oprl 'policy-waits': the grid has no finished run at this budget and these seeds"),
    ):
        with pytest.raises(ConfigError, match=re.escape(needle)):
            delivery_tables(Tracker(store), "tiny", tmp_path / "bad", path, oprl=grid)
    assert not (tmp_path / "bad").exists()


def test_a_population_sweep_gives_each_member_the_run_a_lone_child_has(tmp_path):
    """main, fixed (3 of them) and oprl at seed 0: as one population in one process, and each alone."""
    extra = {"few": {"scheme": "fixed", "sweep": {"scheme.weights": [[0.9, 0.1], [0.1, 0.9]]}}}
    children = children_of(tmp_path, ["main", "few", "oprl"], seeds=(0,), extra_grids=extra)
    packed, alone = (store_uri(tmp_path / name) for name in ("packed", "alone"))
    first = run_sweep("baselines", "delivery", "tiny", children, Tracker(packed), LocalBackend(1), "t", population=64)
    run_sweep("baselines", "delivery", "tiny", children, Tracker(alone), LocalBackend(1), "t", population=1)
    assert [r.status for r in first.results] == ["FINISHED"] * 6
    client, together = child_runs(packed)
    _, lone = child_runs(alone)
    assert together.keys() == lone.keys() and len(together) == 6
    assert len({r.data.tags["pid"] for r in together.values()}) == 1  # one population process
    assert len({r.data.tags["pid"] for r in lone.values()}) == 1  # one worker, one child after the other
    assert client.get_run(first.parent_run_id).data.tags["populations"] == "1"
    for name, run in together.items():
        other = lone[name]
        assert run.data.params == other.data.params and run.data.tags["config_hash"] == other.data.tags["config_hash"]
        assert run.data.metrics.keys() == other.data.metrics.keys()
        assert run.data.metrics["train/loss"] == pytest.approx(other.data.metrics["train/loss"], rel=1e-4)
        files = sorted(a.path for a in client.list_artifacts(run.info.run_id))
        assert files == sorted(a.path for a in MlflowClient(alone).list_artifacts(other.info.run_id))
        assert {"config.toml", "policy.pt", "eval_trace.csv"} <= set(files)
    assert "weight_net.pt" in {
        a.path for a in client.list_artifacts(together["delivery__oprl__M12-K6__s0"].info.run_id)
    }
    again = run_sweep("baselines", "delivery", "tiny", children, Tracker(packed), LocalBackend(1), "t", population=64)
    assert [r.status for r in again.results] == ["SKIPPED"] * 6


def test_deep_sea_treasure_compare_and_table(store, tmp_path, mo_experiments):
    """Every grid trains (treasure main, time penalty auxiliary), lands in MLflow, and tables with CIs."""
    result = oprl(
        "compare", "baselines", "--env", DST, "--budget", "tiny", "--seeds", "1",
        "--experiments", str(mo_experiments), "--tracking-uri", store
    )  # fmt: skip
    assert result.returncode == 0, result.output
    assert "5 finished" in flat(result.stdout)
    mlflow.set_tracking_uri(store)
    runs = mlflow.search_runs(experiment_names=[f"oprl-{DST}"], filter_string="tags.scheme != ''")
    assert sorted(runs["tags.scheme"]) == ["fixed", "main", "main", "main", "oprl"]
    assert (runs["status"] == "FINISHED").all()
    for column in ("metrics.eval/obj0", "metrics.eval/obj1", "metrics.rollout/obj0", "params.mo.main"):
        assert runs[column].notna().all(), column
    # the time penalty is -1 per step, so its greedy return is minus the episode length
    assert np.allclose(runs["metrics.eval/obj1"], -runs["metrics.eval/ep_len"])
    oprl_run = runs[runs["tags.scheme"] == "oprl"].iloc[0]
    assert oprl_run["metrics.balancer/iteration"] >= 1  # at least one WeightUpdate phase ran

    out = tmp_path / "results"
    table = oprl(
        "table", "--env", DST, "--budget", "tiny", "--out", str(out),
        "--experiments", str(mo_experiments), "--tracking-uri", store,
    )  # fmt: skip
    assert table.returncode == 0, table.output
    folder = out / "mo-deep-sea-treasure-v0"
    baselines = (folder / "baselines.md").read_text()
    assert "obj0 (main)" in baselines and "obj1" in baselines and "1/1" in baselines
    assert "w_obj0 (rewarded steps)" in (folder / "weights.md").read_text()
    assert (folder / "curves.png").stat().st_size > 0
    assert f"oprl table --env {DST} --budget tiny" in (folder / "README.md").read_text()
