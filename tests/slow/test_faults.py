"""Faults across real processes with a real store (the slow tier): SIGINT, SIGTERM and SIGKILL of runs,
sweeps and populations, corrupt checkpoints, resume, a Doom run resumed. The faults that need no second
process (refused resumes, divergence, bad experiments files, an unwritable store) are in
tests/test_reliability.py."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import EXPERIMENTS, ROOT, all_runs, flat, one_line_error, oprl, store_uri, tiny_experiments, train_cmd
from mlflow.tracking import MlflowClient

from oprl_cli import checkpoint
from oprl_cli.runner import stale


def spawn(*args, **kw):
    """The real `oprl` entry point as a background process (its own session: signals reach it alone)."""
    return subprocess.Popen(
        [sys.executable, "-c", "from oprl_cli.cli import main; main()", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        **kw,
    )


def wait_for(predicate, timeout=120, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def checkpoints_of(store_dir: Path, n=1):
    """Run ids whose checkpoint folder holds at least `n` checkpoints."""
    root = store_dir / "checkpoints"
    return [d.name for d in root.iterdir() if len(checkpoint.files(d)) >= n] if root.is_dir() else []


def histories(client, run_id):
    """Every metric's (step, value) history except wall-clock figures."""
    run = client.get_run(run_id)
    return {
        key: [(m.step, m.value) for m in client.get_metric_history(run_id, key)]
        for key in run.data.metrics
        if not key.startswith("perf/")
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of the tiny OP-RL config (in this process): its metric histories."""
    root = tmp_path_factory.mktemp("reference")
    store = store_uri(root / "mlruns")
    result = oprl(*train_cmd(store))
    assert result.returncode == 0, result.output
    client, (run,) = all_runs(store)
    assert not (root / "mlruns" / "checkpoints" / run.info.run_id).exists()  # removed once FINISHED
    return histories(client, run.info.run_id)


def stopped(proc, sig, store, run_id):
    """Sends `sig` to a training process; its last stderr line, and the checkpoint step its run records."""
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"error: {sig.name} at env step ") and "checkpoint saved" in line, line
    assert f"resume with: oprl train --resume {run_id} --tracking-uri {store}" in line
    _, (run,) = all_runs(store)
    assert run.info.status == "KILLED"
    return int(run.data.tags["checkpoint_step"])


@pytest.mark.xdist_group("reference")
def test_sigint_checkpoints_and_a_resume_past_a_corrupt_newest_checkpoint_equals_an_uninterrupted_run(
    tmp_path, reference
):
    store = store_uri(tmp_path / "mlruns")
    proc = spawn(*train_cmd(store))
    (run_id,) = wait_for(lambda: checkpoints_of(tmp_path / "mlruns", 2), what="two checkpoints")
    step = stopped(proc, signal.SIGINT, store, run_id)
    folder = tmp_path / "mlruns" / "checkpoints" / run_id
    (newest_step, newest), (older_step, _) = checkpoint.files(folder)[:2]
    assert newest_step == step
    client, _ = all_runs(store)
    # the store holds nothing past the checkpoint the resume starts from
    assert max(m.step for m in client.get_metric_history(run_id, "rollout/deliveries")) <= step
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])  # truncated, as by a full disk

    resumed = oprl("train", "--resume", run_id, "--tracking-uri", store)
    assert resumed.returncode == 0, resumed.output
    assert f"checkpoint {newest.name}: unreadable" in flat(resumed.stdout)
    assert f"resuming run {run_id} at env step {older_step}" in flat(resumed.stdout)
    client, (run,) = all_runs(store)
    assert run.info.status == "FINISHED" and run.data.tags["resumed"] == f"{older_step};"
    # every metric, every step, the same values: nothing logged twice between the two checkpoints
    assert histories(client, run_id) == reference


def test_sigterm_checkpoints_and_a_resume_with_every_checkpoint_corrupt_is_one_line(tmp_path):
    store = store_uri(tmp_path / "mlruns")
    proc = spawn(*train_cmd(store))
    (run_id,) = wait_for(lambda: checkpoints_of(tmp_path / "mlruns"), what="a first checkpoint")
    step = stopped(proc, signal.SIGTERM, store, run_id)
    folder = tmp_path / "mlruns" / "checkpoints" / run_id
    assert checkpoint.files(folder)[0][0] == step
    for _, path in checkpoint.files(folder):
        path.write_bytes(b"not a checkpoint")
    line = one_line_error(oprl("train", "--resume", run_id, "--tracking-uri", store))
    assert line.startswith("error: no readable checkpoint in ") and "unreadable" in line
    _, (run,) = all_runs(store)
    assert run.info.status == "KILLED"


@pytest.mark.xdist_group("reference")
def test_kill_9_leaves_a_stale_running_run_that_resume_continues(tmp_path, reference):
    store = store_uri(tmp_path / "mlruns")
    proc = spawn(*train_cmd(store))
    wait_for(lambda: checkpoints_of(tmp_path / "mlruns", 2), what="two checkpoints")
    proc.kill()
    proc.wait()
    client, (run,) = all_runs(store)
    assert run.info.status == "RUNNING"  # nobody could end it; its pid tag tells it is stale
    resumed = oprl("train", "--resume", run.info.run_id, "--tracking-uri", store)
    assert resumed.returncode == 0, resumed.output
    assert histories(client, run.info.run_id) == reference


def sweep_cmd(store, experiments, *extra, population=1):
    """A sweep of lone children (population 1) unless `population` says otherwise."""
    return [
        "compare", "baselines", "--budget", "tiny", "--only", "main", "--workers", "2",
        "--tracking-uri", store, "--experiments", str(experiments), "--population", str(population), *extra,
    ]  # fmt: skip


def by_hash(store):
    """config_hash -> statuses of its runs (children only)."""
    out = {}
    for run in all_runs(store)[1]:
        if "config_hash" in run.data.tags:
            out.setdefault(run.data.tags["config_hash"], []).append(run.info.status)
    return out


def checkpointing_sweep(tmp_path):
    """The tiny grids, 3,000 steps a child, a checkpoint every 500 steps; and a fresh store."""
    experiments = tiny_experiments(tmp_path / "experiments.toml", seeds=(0,), steps=3000)
    text = experiments.read_text().replace("log_interval = 200", 'log_interval = 200\n"checkpoint.every_steps" = 500')
    experiments.write_text(text)
    return experiments, store_uri(tmp_path / "mlruns")


def test_ctrl_c_on_a_sweep_checkpoints_its_children_and_a_rerun_resumes_them(tmp_path):
    experiments, store = checkpointing_sweep(tmp_path)
    proc = spawn(*sweep_cmd(store, experiments))
    wait_for(lambda: len(checkpoints_of(tmp_path / "mlruns")) >= 2, what="both running children's checkpoints")
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole process group
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 130, err
    assert "interrupted: running children saved a checkpoint and are KILLED" in err.strip().splitlines()[-1]
    client, runs = all_runs(store)
    kids = [r for r in runs if "config_hash" in r.data.tags]
    assert sorted(r.info.status for r in kids) == ["KILLED", "KILLED"]  # the third child never started
    for run in kids:
        assert checkpoint.files(Path(run.data.tags["checkpoint_dir"]))
    (parent,) = [r for r in runs if "sweep" in r.data.tags]
    assert parent.info.status == "KILLED"

    again = oprl(*sweep_cmd(store, experiments))
    assert again.returncode == 0, again.output
    assert "3 finished (2 of them resumed)" in flat(again.stdout)
    assert sorted(by_hash(store).values()) == [["FINISHED"]] * 3  # resumed in the same runs: no duplicates


def test_kill_9_of_one_child_fails_it_alone_and_a_rerun_resumes_it(tmp_path):
    experiments, store = checkpointing_sweep(tmp_path)
    proc = spawn(*sweep_cmd(store, experiments))
    (victim,) = wait_for(lambda: checkpoints_of(tmp_path / "mlruns")[:1], what="a child's checkpoint")
    client = MlflowClient(store)
    pid = int(client.get_run(victim).data.tags["pid"])
    os.kill(pid, signal.SIGKILL)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 1  # one child failed
    assert "child process died (killed by signal 9)" in flat(err)
    run = client.get_run(victim)
    assert run.info.status == "FAILED" and run.data.tags["oprl.process_died"] == "true"
    assert sorted(s for v in by_hash(store).values() for s in v) == ["FAILED", "FINISHED", "FINISHED"]

    again = oprl(*sweep_cmd(store, experiments))
    assert again.returncode == 0, again.output
    assert "1 finished (1 of them resumed), 2 skipped" in flat(again.stdout)
    assert client.get_run(victim).info.status == "FINISHED"
    assert sorted(by_hash(store).values()) == [["FINISHED"]] * 3


def test_kill_9_of_a_population_fails_its_members_only_and_a_rerun_resumes_them(tmp_path):
    """main (3 children) + oprl (1) on 2 workers: two populations of 2; one is killed with SIGKILL."""
    experiments, store = checkpointing_sweep(tmp_path)
    cmd = sweep_cmd(store, experiments, "--only", "oprl", population=8)
    proc = spawn(*cmd)
    (victim,) = wait_for(lambda: checkpoints_of(tmp_path / "mlruns")[:1], what="a member's checkpoint")
    client = MlflowClient(store)
    pid = int(client.get_run(victim).data.tags["pid"])
    members = [r for r in all_runs(store)[1] if r.data.tags.get("pid") == str(pid) and "config_hash" in r.data.tags]
    assert len(members) == 2  # the victim's population: one process, two runs
    os.kill(pid, signal.SIGKILL)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 1 and "child process died (killed by signal 9)" in flat(err)
    for run in members:
        run = client.get_run(run.info.run_id)
        assert run.info.status == "FAILED" and run.data.tags["oprl.process_died"] == "true"
    assert sorted(s for v in by_hash(store).values() for s in v) == ["FAILED", "FAILED", "FINISHED", "FINISHED"]

    again = oprl(*cmd)
    assert again.returncode == 0, again.output
    assert "2 finished (2 of them resumed), 2 skipped" in flat(again.stdout)
    assert sorted(by_hash(store).values()) == [["FINISHED"]] * 4  # resumed in the same runs: no duplicates


def test_a_sweep_rerun_resumes_children_left_running_by_a_killed_driver(tmp_path):
    experiments, store = checkpointing_sweep(tmp_path)
    proc = spawn(*sweep_cmd(store, experiments, "--only", "oprl"))  # main (3) + oprl (1)
    wait_for(lambda: len(checkpoints_of(tmp_path / "mlruns")) >= 2, what="two children's checkpoints")
    os.killpg(proc.pid, signal.SIGKILL)  # driver and children at once: nobody ends any run
    proc.wait()
    # until the killed processes are gone as a rerun judges them (a zombie not yet reaped still has its pid)
    left = [r for r in all_runs(store)[1] if r.info.status == "RUNNING"]
    wait_for(lambda: all(map(stale, left)), what="the killed sweep's processes to be gone")
    statuses = by_hash(store)
    assert ["RUNNING"] in statuses.values()
    again = oprl(*sweep_cmd(store, experiments, "--only", "oprl"))
    assert again.returncode == 0, again.output
    assert sorted(by_hash(store).values()) == [["FINISHED"]] * 4
    parents = sorted((r.info.start_time, r.info.status) for r in all_runs(store)[1] if "sweep" in r.data.tags)
    assert [status for _, status in parents] == ["KILLED", "FINISHED"]  # the dead driver's sweep run ended


def test_a_doom_run_resumes_from_its_checkpoint_with_fresh_episodes(tmp_path):
    store = store_uri(tmp_path / "mlruns")
    sets = ["total_steps=4000", "n_envs=4", "env_workers=2", "eval_episodes=1", "log_interval=200"]
    sets += ["doom.scenario.episode_steps=100", "checkpoint.every_steps=400"]
    sets += ["scheme.oprl.capacity=4", "scheme.oprl.retain=2", "scheme.oprl.weight_updates=5"]
    args = ["train", "--env", "doom", "--scheme", "oprl", "--tracking-uri", store, "--experiments", str(EXPERIMENTS)]
    proc = spawn(*args, *[x for item in sets for x in ("--set", item)])
    (run_id,) = wait_for(lambda: checkpoints_of(tmp_path / "mlruns"), timeout=180, what="a first checkpoint")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    client = MlflowClient(store)
    step = int(client.get_run(run_id).data.tags["checkpoint_step"])
    iterations = [m.value for m in client.get_metric_history(run_id, "balancer/iteration")]

    resumed = oprl("train", "--resume", run_id, "--tracking-uri", store)
    assert resumed.returncode == 0, resumed.output
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED" and run.data.tags["resumed"] == f"{step};"
    loss_steps = [m.step for m in client.get_metric_history(run_id, "train/policy_loss")]
    assert loss_steps == sorted(set(loss_steps)) and loss_steps[-1] >= 4000 - 4  # each step logged once
    after = [m.value for m in client.get_metric_history(run_id, "balancer/iteration")][len(iterations) :]
    assert iterations and after and after[0] == iterations[-1] + 1  # OP-RL's state came back with the run
    assert "policy.pt" in {a.path for a in client.list_artifacts(run_id)}
