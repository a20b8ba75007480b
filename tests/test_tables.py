"""Tables and figures from a real store filled by a tiny real sweep; the statistics are in test_stats.py."""

import re

import pandas as pd
import pytest
from conftest import flat, one_line_error, oprl, tiny_experiments

from oprl_cli import paper
from oprl_cli.collect import MISSING, Cell
from oprl_cli.tables import delivery_tables, write
from oprl_cli.tracking import Tracker

# module fixtures: one worker builds them
pytestmark = pytest.mark.xdist_group("tables")


def test_tables_structure_paper_columns_and_provenance(swept):
    tmp, path, store = swept
    ts = delivery_tables(Tracker(store), "tiny", tmp / "results" / "delivery", path)
    t1 = ts.tables["table1"][1]
    assert list(t1.columns) == ["setting", "seeds", "deliveries", "charges", "deliveries (paper)", "charges (paper)"]
    assert t1["setting"].tolist()[:6] == [f"eq. (10), δ = {d}" for d in (5, 7, 9, 11, 13, 15)]
    assert t1["deliveries (paper)"].tolist()[:6] == [str(paper.TABLE1_DYNAMIC[d][0]) for d in (5, 7, 9, 11, 13, 15)]
    assert t1.iloc[6]["setting"].startswith("OP-RL") and t1.iloc[6]["deliveries (paper)"] == "11"
    assert t1.iloc[-1]["setting"] == "exact optimum (DP)" and t1.iloc[-1]["deliveries"] == "3"
    assert all(s == "1/1" for s in t1["seeds"][:-1])
    t2 = ts.tables["table2"][1]
    assert {"battery (ours)", "w_c (ours)", "w_d (ours)", "battery (paper)", "process (paper)", "w_c (paper)"} <= set(
        t2.columns
    )
    assert t2["w_c (paper)"].tolist()[:16] == paper.TABLE2["w_c"]
    base = ts.tables["baselines"][1]
    assert set(base["scheme"]) == {"main", "fixed", "dynamic", "oprl"} and "paper's claim" in base.columns
    assert {"deliveries IQM", "P(OP-RL delivers more)"} <= set(base.columns)
    # one seed: the interval is the value alone, and P(OP-RL > row) is 0, 0.5 or 1
    assert set(base.loc[base["scheme"] != "oprl", "P(OP-RL delivers more)"]) <= {"0.00", "0.50", "1.00"}
    assert ts.notes == []
    assert ts.provenance["budget"] == "tiny" and ts.provenance["latest sweep run"] != MISSING
    files = write(ts, tmp / "results" / "delivery", "csv")
    assert pd.read_csv(tmp / "results" / "delivery" / "table1.csv")["setting"].iloc[0] == "eq. (10), δ = 5"
    readme = (tmp / "results" / "delivery" / "README.md").read_text()
    assert "## Provenance" in readme and "latest sweep run" in readme and "git commits of the runs" in readme
    # each row's runs as a link to MLflow's compare view, e.g. the OP-RL row's single run
    (oprl_run,) = [
        r.info.run_id for r in Tracker(store).search_runs("oprl-delivery") if r.data.tags.get("scheme") == "oprl"
    ]
    assert "## The runs behind each row" in readme and f"mlflow ui --backend-store-uri {store}" in readme
    link = f"- oprl / M12-K6 (1 runs): [compare](http://127.0.0.1:5000/#/compare-runs?runs=%5B%22{oprl_run}%22%5D"
    assert link in readme and readme.count("[compare](") == 15  # one per setting of the 15 children
    assert {f.name for f in files} == {"table1.csv", "table2.csv", "baselines.csv", "README.md"}
    for fig in ("fig6a.png", "fig6b.png", "fig7.png", "balancer.png", "clauses.png"):
        assert (tmp / "results" / "delivery" / fig).stat().st_size > 10_000


def test_a_missing_run_is_a_dash_with_a_note(swept, tmp_path):
    _, path, store = swept
    two_seeds = tiny_experiments(tmp_path / "experiments.toml", seeds=(0, 1), steps=400)
    ts = delivery_tables(Tracker(store), "tiny", tmp_path / "out", two_seeds)
    t1 = ts.tables["table1"][1]
    assert t1["seeds"].iloc[0] == "1/2"
    assert "missing run: delivery__dynamic__eq10-delta5__s1" in ts.notes
    empty = delivery_tables(Tracker(store), "paper", tmp_path / "out2", path)
    assert empty.tables["table1"][1]["deliveries"].iloc[0] == MISSING


def test_table_seeds_expects_the_seeds_a_compare_seeds_sweep_ran(swept, tmp_path):
    """`oprl table --seeds N` expects seeds 0..N-1 (as `oprl compare --seeds N`), not the file's list, and
    its README's Regenerate line repeats the flag; N < 1 is refused by Typer."""
    _, path, store = swept
    argv = ["table", "--budget", "tiny", "--seeds", "3", "--out", str(tmp_path), "--tracking-uri", store]
    result = oprl(*argv, "--experiments", str(path))
    assert result.returncode == 0, result.output
    table1 = (tmp_path / "delivery" / "table1.md").read_text()
    assert "| 1/3 " in table1 and "| 1/1 " not in table1
    readme = (tmp_path / "delivery" / "README.md").read_text()
    assert "--seeds 3 --budget tiny" in readme and "missing run: delivery__dynamic__eq10-delta5__s2" in readme
    assert "--seeds" in one_line_error(oprl("table", "--seeds", "0", "--tracking-uri", store))


def test_the_screen_leaves_out_the_rows_without_runs_the_files_keep_them(swept, tmp_path):
    _, path, store = swept
    argv = ["table", "--budget", "paper", "--out", str(tmp_path), "--tracking-uri", store, "--experiments", str(path)]
    result = oprl(*argv)
    assert result.returncode == 0, result.output
    words = flat(result.stdout)
    assert "rows without finished runs at this budget: in the files only" in words
    assert "note: 15 expected runs missing (named in" in words and "missing run:" not in words
    assert "exact optimum" in words and "δ = 5" not in words  # the DP row rests on no run; eq. (10) has none
    assert "budget paper: 400,000 env steps per run" in words and "the paper budget is" not in words
    assert "eq. (10), δ = 5" in (tmp_path / "delivery" / "table1.md").read_text()


def test_an_archive_of_the_store_gives_the_same_tables_and_answers_its_reads(swept, tmp_path):
    from oprl_cli.archive import Archive, export

    tmp, path, store = swept
    tracker = Tracker(store)
    count = export(tracker, "delivery", "tiny", tmp_path / "runs.json.gz")
    archive = Archive(tmp_path / "runs.json.gz")
    live = delivery_tables(tracker, "tiny", tmp_path / "live", path)
    replay = delivery_tables(archive, "tiny", tmp_path / "archived", path)
    assert live.tables.keys() == replay.tables.keys() and live.notes == replay.notes
    for stem, (_title, frame) in live.tables.items():
        pd.testing.assert_frame_equal(frame, replay.tables[stem][1], obj=stem)
    assert replay.provenance["tracking store"] == f"archive:{tmp_path / 'runs.json.gz'}"
    assert replay.provenance["latest sweep run"] == live.provenance["latest sweep run"]
    assert set(replay.figures) == set(live.figures)
    # every FINISHED child and sweep run of the budget, with the artifacts the tables open
    children = [r for r in tracker.search_runs("oprl-delivery") if "config_hash" in r.data.tags]
    assert count == len(archive.search_runs("oprl-delivery")) and count > len(children) > 10
    run = next(r for r in children if r.data.tags["scheme"] == "oprl")
    rid = run.info.run_id
    assert archive.download_text(rid, "config.toml") == tracker.download_text(rid, "config.toml")
    assert archive.metric_keys(rid) == tracker.metric_keys(rid)
    for key in ("rollout/deliveries", "eval/deliveries"):
        assert archive.metric_history(rid, key)[-5:] == tracker.metric_history(rid, key)[-5:]
    policy = archive.download_torch(rid, "policy.pt")
    assert all((policy[k] == v).all() for k, v in tracker.download_torch(rid, "policy.pt").items())
    assert archive.search_runs("oprl-doom") == []
    # `oprl compare --export` rewrote the same archive as children finished, and once the sweep closed
    # (when, and how often: test_archive.py's live export test)
    swept_archive = Archive(tmp / "runs-tiny.json.gz")
    assert swept_archive.records.keys() == archive.records.keys()
    exported = [
        int(n) for n in re.findall(r"^exported (\d+) runs of delivery", (tmp / "compare.log").read_text(), re.M)
    ]
    assert exported == sorted(exported) and exported[-1] == count


def test_the_trace_run_is_the_seed_nearest_the_median():
    """Table II and Fig. 10 show a typical seed's trace (issue 35): nearest the median, the lowest seed of a
    tie; a run without the metric is never chosen over one with it."""
    per_seed = [4, 9, 7, 11, 10, 11, 11, 11, 11, float("nan")]  # median 11: seeds 3, 5, 6, 7, 8
    runs = pd.DataFrame({"seed": range(10), "run_name": [f"s{i}" for i in range(10)], "deliveries": per_seed})
    cell = Cell("oprl", "M300-K150", [], runs.sample(frac=1, random_state=0))
    assert cell.median_run("deliveries")["run_name"] == "s3"
    assert Cell("oprl", "x", [], runs.iloc[[0, 1, 2]]).median_run("deliveries")["seed"] == 2  # 4, 9, 7: median 7
    assert "_distance" not in cell.median_run("deliveries")


def test_doom_table3_sets_main_only_and_its_late_start_control_beside_op_rl():
    """Table III's extra rows (issue 35): main-only at OP-RL's gamma and the control held back as long as
    OP-RL's policy waits (grid main-late), each with its own runs; the other gammas stay out of it."""
    from oprl_cli.collect import Collected
    from oprl_cli.experiments import expand
    from oprl_cli.tables.doom import doom_table3

    configs = {}
    for grid, cfg in expand("doom", "medium", seeds=1):
        configs.setdefault((grid, cfg.setting), []).append(cfg)
    kills = {"main": 3.0, "main-late": 20.0, "oprl": 39.0}
    cells = {}
    for (grid, setting), cfgs in configs.items():
        runs = pd.DataFrame({"seed": [0], "kills": [kills.get(grid, 1.0)], "clips": [0.0], "medkits": [1.0]})
        cells[(grid, setting)] = Cell(grid, setting, cfgs, runs if grid in kills else runs.iloc[0:0])
    scripted = {"kills": [30.0], "clips": [6.0], "medkits": [13.0]}
    table = doom_table3(Collected("doom", "medium", cells), scripted, 1).set_index("setting")
    assert table.loc["OP-RL (M500-K150)", "kills"] == "39.00"
    assert table.loc["main-only (gamma0.95; not in the paper's table)", "kills"] == "3.00"
    control = table.loc["control: main-only, late start (gamma0.95-start60000; not in the paper's table)"]
    assert control["kills"] == "20.00" and control["kills (paper)"] == MISSING
    assert not any("gamma0.9;" in s or "gamma0.99" in s for s in table.index)
