"""The compact archive (oprl_cli/archive.py): downsampling, what an export keeps, bad archives as one-line
errors. Every committed archive rebuilding its committed tables is in the slow tier
(tests/slow/test_committed_archives.py); the round trip from a live store (export, then the same tables
from the archive) is in test_tables.py, on the store its tiny sweep made."""

import gzip

import pytest
from conftest import ROOT, flat, one_line_error, oprl

from oprl_cli.archive import KEEP_LAST, MAX_POINTS, MAX_POLICY_BYTES, Archive, LiveExport, downsample, export
from oprl_cli.runner import experiment_name
from oprl_cli.tracking import Tracker

COMMITTED = sorted(ROOT.glob("results/**/runs*.json.gz"))


def test_downsampling_keeps_the_ends_the_extremes_and_a_bounded_count():
    points = [(i * 10, float((i * 37) % 101)) for i in range(5000)]
    points[1234] = (12340, 999.0)
    points[4321] = (43210, -5.0)
    kept = downsample(points)
    assert len(kept) <= MAX_POINTS + KEEP_LAST + 2
    assert kept[-KEEP_LAST:] == points[-KEEP_LAST:] and kept[0] == points[0]
    assert (12340, 999.0) in kept and (43210, -5.0) in kept
    assert [s for s, _ in kept] == sorted({s for s, _ in kept})  # in step order, no duplicates
    short = points[:MAX_POINTS]
    assert downsample(short) == short


def test_bad_archives_and_sources_are_one_line_errors(tmp_path):
    corrupt = tmp_path / "runs.json.gz"
    corrupt.write_bytes(b"not gzip at all")
    (tmp_path / "buffers").mkdir()
    (tmp_path / "buffers" / "s0.npz").write_bytes(b"")
    wrong = tmp_path / "other.json.gz"
    with gzip.open(wrong, "wt") as f:
        f.write('{"format": 99}')
    cases = [
        (["--archive", str(tmp_path / "missing.json.gz")], "no such file"),
        (["--archive", str(corrupt)], "not a readable oprl archive"),
        (["--archive", str(wrong)], "not an oprl archive of format 1"),
        (["--archive", str(tmp_path / "buffers")], "a folder with no *.json.gz archive in it"),
        (["--archive", str(COMMITTED[0]), "--env", "doom"], "holds runs of"),
        (["--archive", str(COMMITTED[0]), "--tracking-uri", "sqlite:///x.db"], "give one source of runs"),
    ]
    for args, message in cases:
        assert message in flat(one_line_error(oprl("table", *args, "--out", str(tmp_path / "out")))), args
    assert not (tmp_path / "out").exists()


def test_exporting_an_empty_store_says_so_and_writes_nothing(tmp_path, store):
    out = tmp_path / "runs.json.gz"
    line = one_line_error(oprl("export", "--budget", "paper", "--out", str(out), "--tracking-uri", store))
    assert "no FINISHED run of delivery at budget 'paper'" in flat(line)
    assert not out.exists() and not any(p.name.startswith(".") for p in tmp_path.iterdir() if p.is_file())


def test_a_large_trace_is_exported_and_only_a_large_policy_is_left_out(tmp_path, store):
    """A Doom OP-RL run's greedy trace (5 x 1,000 steps) outgrew the old cap on every artifact and the
    tables could not be rebuilt from its archive; the cap is the policy's alone."""
    tracker = Tracker(store)
    trace = "step,kills,w_kills\n" + "".join(f"{i},{i % 3},0.5\n" for i in range(MAX_POLICY_BYTES // 8))
    assert len(trace) > MAX_POLICY_BYTES
    for name, policy in (("small", b"p" * 10), ("large", b"p" * (MAX_POLICY_BYTES + 1))):
        handle = tracker.start_run(experiment_name("doom"), name, {"budget": "tiny", "config_hash": name}, {})
        handle.log_text("seed = 0\n", "config.toml")
        handle.log_text(trace, "eval_trace.csv")
        handle.log_bytes(policy, "policy.pt")
        handle.finish("FINISHED")
    out = tmp_path / "runs.json.gz"
    assert export(tracker, "doom", "tiny", out) == 2
    archive = Archive(out)
    for record in archive.records.values():
        rid = record["run_id"]
        assert archive.download_text(rid, "eval_trace.csv") == trace
        assert archive.download_text(rid, "config.toml") == "seed = 0\n"
        assert ("policy.pt" in record["artifacts"]) == (record["run_name"] == "small")


def test_speed_and_loss_histories_are_left_out_with_their_final_values_kept(tmp_path, store):
    """No table reads the `perf/` or `train/` histories: the archive keeps their last values only."""
    tracker = Tracker(store)
    handle = tracker.start_run(experiment_name("delivery"), "r", {"budget": "tiny", "config_hash": "h"}, {})
    for step in range(3):
        handle.log_metrics({"rollout/deliveries": step, "perf/sps": 10 * step, "train/loss": 0.5 / (step + 1)}, step)
    handle.finish("FINISHED")
    out = tmp_path / "runs.json.gz"
    assert export(tracker, "delivery", "tiny", out) == 1
    archive = Archive(out)
    (rid,) = archive.records
    assert archive.metric_history(rid, "rollout/deliveries") == [(0, 0.0), (1, 1.0), (2, 2.0)]
    assert archive.metric_history(rid, "perf/sps") == [] and archive.metric_history(rid, "train/loss") == []
    assert archive.records[rid]["metrics"]["perf/sps"] == 20.0
    assert archive.records[rid]["metrics"]["train/loss"] == pytest.approx(0.5 / 3)


def test_window_means_from_an_archive_are_those_of_the_whole_history(tmp_path, store):
    """A downsampled history keeps exact window statistics (80 windows of the run's env steps), so the
    per-window means of the curves table and figures are those of every episode, not of the ~220 kept;
    an archive without them (exported before) says so (None); a history kept whole needs none."""
    tracker = Tracker(store)
    params = {"budget": "tiny", "config_hash": "h"}
    handle = tracker.start_run(experiment_name("doom"), "r", params, {"total_steps": 8000})
    for step in range(0, 8000, 2):  # 4,000 episodes, their kills rising and not evenly sampled
        handle.log_metrics({"rollout/kills": (step // 1000) ** 2 + step % 7}, step)
    handle.log_metrics({"eval/kills": 3.0}, 8000)
    handle.finish("FINISHED")
    out = tmp_path / "runs.json.gz"
    export(tracker, "doom", "tiny", out)
    archive = Archive(out)
    (rid,) = archive.records
    assert len(archive.metric_history(rid, "rollout/kills")) <= MAX_POINTS + KEEP_LAST + 2
    whole = tracker.metric_windows(rid, "rollout/kills", 8000, 8)
    assert whole[0].tolist() == [500.0] * 8  # each eighth: 500 episodes
    for n in (8, 40, 80):
        counts, sums = archive.metric_windows(rid, "rollout/kills", 8000, n)
        expected_counts, expected_sums = tracker.metric_windows(rid, "rollout/kills", 8000, n)
        assert counts.tolist() == expected_counts.tolist() and sums == pytest.approx(expected_sums)
    assert archive.metric_windows(rid, "rollout/kills", 8000, 3) is None  # 3 does not divide 80
    assert "eval/kills" not in archive.records[rid]["windows"]  # kept whole: exact without them
    assert archive.metric_windows(rid, "eval/kills", 8000, 8)[1].tolist() == [0.0] * 7 + [3.0]
    del archive.records[rid]["windows"]  # an archive from before the windows were exported
    assert archive.metric_windows(rid, "rollout/kills", 8000, 8) is None


def test_several_archives_of_one_env_and_budget_read_as_one(tmp_path, store):
    """Runs exported from two stores (two machines) make one table set: `oprl table --archive A --archive B`;
    a run in both is read once; archives of another env or budget are refused in one line."""
    tracker = Tracker(store)

    def finished(name):
        handle = tracker.start_run(experiment_name("delivery"), name, {"budget": "tiny", "config_hash": name}, {})
        handle.log_metrics({"rollout/deliveries": 1.0}, 0)
        handle.finish("FINISHED")

    finished("first")
    early, late = tmp_path / "early.json.gz", tmp_path / "late.json.gz"
    export(tracker, "delivery", "tiny", early)
    finished("second")
    export(tracker, "delivery", "tiny", late)
    merged = Archive([early, late])
    assert sorted(r["run_name"] for r in merged.records.values()) == ["first", "second"]
    assert len(merged.sources) == 2 and merged.uri == f"archive:{early}, {late}"
    assert merged.find_experiment(experiment_name("delivery")) is None  # two stores: no single MLflow link
    folder = Archive(tmp_path)  # a folder: the archives in it, by name; the provenance names the files
    assert folder.records == merged.records and folder.paths == [early, late]
    assert folder.uri == f"archive:{tmp_path}" and folder.files == f"{early}, {late}"
    args = ["table", "--archive", str(early), "--archive", str(COMMITTED[0]), "--out", str(tmp_path / "out")]
    assert "archives of one env and budget only" in flat(one_line_error(oprl(*args)))
    assert not (tmp_path / "out").exists()


def test_a_live_export_is_rewritten_after_children_finish_once_per_burst(tmp_path, store):
    """`oprl compare --export`: a child's end marks the archive stale, the sweep's next event rewrites it
    (a population's members end together: one export); a killed child writes nothing; a failed write is
    one line and no exception (the runs are safe in the store)."""
    tracker = Tracker(store)

    def run(name, status):
        handle = tracker.start_run(experiment_name("delivery"), name, {"budget": "tiny", "config_hash": name}, {})
        handle.finish(status)

    out, lines, warnings = tmp_path / "live.json.gz", [], []
    live = LiveExport(tracker, "delivery", "tiny", out, lines.append, lines.append)
    run("a", "FINISHED")
    run("b", "FINISHED")
    live.on_event({"run": "a", "kind": "end", "status": "FINISHED"})
    live.on_event({"run": "b", "kind": "end", "status": "FINISHED"})
    assert not out.exists() and live.stale
    live.on_event({"run": "c", "kind": "progress"})
    assert sorted(r["run_name"] for r in Archive(out).records.values()) == ["a", "b"]
    assert lines == [f"exported 2 runs of delivery (tiny budget) to {out}"]
    run("c", "KILLED")
    live.on_event({"run": "c", "kind": "end", "status": "KILLED"})
    live.on_event({"run": "d", "kind": "start"})
    assert len(lines) == 1  # nothing new finished: no export
    run("d", "FINISHED")
    live.on_event({"run": "d", "kind": "end", "status": "FINISHED"})
    live.flush()  # the sweep's end (or an interrupt) writes what is stale
    assert sorted(r["run_name"] for r in Archive(out).records.values()) == ["a", "b", "d"]
    (tmp_path / "file").write_text("")
    broken = LiveExport(tracker, "delivery", "tiny", tmp_path / "file" / "x.json.gz", lines.append, warnings.append)
    broken.flush()
    assert len(lines) == 2 and warnings[-1].startswith(f"--export {tmp_path / 'file' / 'x.json.gz'}: not written (")
