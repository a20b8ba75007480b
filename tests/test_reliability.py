"""Faults with real processes and a real store: SIGINT, SIGTERM and SIGKILL of runs and sweeps, corrupt
checkpoints, resume, divergence; bad input at the command line (exit code, one line, nothing written)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import EXPERIMENTS, ROOT, TINY_GAME, flat, oprl_cli
from mlflow.tracking import MlflowClient
from test_sweep import tiny_experiments

from oprl_cli import checkpoint

TINY = [f"{k}={v}".replace(" ", "") for k, v in TINY_GAME.items()] + [
    "total_steps=3000",
    "dqn.learning_starts=200",
    "log_interval=500",
    "scheme.oprl.capacity=20",
    "scheme.oprl.retain=10",
    "scheme.oprl.weight_updates=20",
    "checkpoint.every_steps=500",
]


def train_cmd(store, *extra):
    args = ["train", "--scheme", "oprl", "--tracking-uri", store, "--experiments", str(EXPERIMENTS), *extra]
    for item in TINY:
        args += ["--set", item]
    return args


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


def all_runs(store, env="oprl-delivery"):
    client = MlflowClient(store)
    exp = client.get_experiment_by_name(env)
    return client, ([] if exp is None else client.search_runs([exp.experiment_id]))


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
    """An uninterrupted run of the tiny OP-RL config: its store and its metric histories."""
    root = tmp_path_factory.mktemp("reference")
    store = f"sqlite:///{root / 'mlruns' / 'mlflow.db'}"
    result = oprl_cli(*train_cmd(store), timeout=300)
    assert result.returncode == 0, result.stderr
    client, (run,) = all_runs(store)
    assert not (root / "mlruns" / "checkpoints" / run.info.run_id).exists()  # removed once FINISHED
    return histories(client, run.info.run_id)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_saves_a_checkpoint_and_the_resumed_run_equals_an_uninterrupted_one(tmp_path, reference, sig):
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    proc = spawn(*train_cmd(store))
    (run_id,) = wait_for(lambda: checkpoints_of(tmp_path / "mlruns"), what="a first checkpoint")
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"error: {sig.name} at env step ") and "checkpoint saved" in line
    assert f"resume with: oprl train --resume {run_id} --tracking-uri {store}" in line
    client, (run,) = all_runs(store)
    assert run.info.status == "KILLED"
    step = int(run.data.tags["checkpoint_step"])
    assert checkpoint.files(tmp_path / "mlruns" / "checkpoints" / run_id)[0][0] == step
    # the store holds nothing past the checkpoint the resume starts from
    assert max(m.step for m in client.get_metric_history(run_id, "rollout/deliveries")) <= step

    resumed = oprl_cli("train", "--resume", run_id, "--tracking-uri", store, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming run {run_id} at env step {step}" in flat(resumed.stdout)
    client, (run,) = all_runs(store)
    assert run.info.status == "FINISHED" and run.data.tags["resumed"] == f"{step};"
    assert histories(client, run_id) == reference  # every metric, every step, the same values


def test_kill_9_leaves_a_stale_running_run_that_resume_continues(tmp_path, reference):
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    proc = spawn(*train_cmd(store))
    wait_for(lambda: checkpoints_of(tmp_path / "mlruns", 2), what="two checkpoints")
    proc.kill()
    proc.wait()
    client, (run,) = all_runs(store)
    assert run.info.status == "RUNNING"  # nobody could end it; its pid tag tells it is stale
    resumed = oprl_cli("train", "--resume", run.info.run_id, "--tracking-uri", store, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert histories(client, run.info.run_id) == reference


def test_a_corrupt_newest_checkpoint_falls_back_to_the_previous_one(tmp_path, reference):
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    proc = spawn(*train_cmd(store))
    (run_id,) = wait_for(lambda: checkpoints_of(tmp_path / "mlruns", 2), what="two checkpoints")
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    folder = tmp_path / "mlruns" / "checkpoints" / run_id
    (newest_step, newest), (older_step, _) = checkpoint.files(folder)[:2]
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])  # truncated, as by a full disk

    resumed = oprl_cli("train", "--resume", run_id, "--tracking-uri", store, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"checkpoint {newest.name}: unreadable" in flat(resumed.stdout)
    assert f"resuming run {run_id} at env step {older_step}" in flat(resumed.stdout)
    client, _ = all_runs(store)
    assert histories(client, run_id) == reference  # nothing logged twice between the two checkpoints


def test_every_checkpoint_corrupt_is_one_line_and_leaves_the_run_as_it_was(tmp_path):
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    proc = spawn(*train_cmd(store))
    (run_id,) = wait_for(lambda: checkpoints_of(tmp_path / "mlruns", 2), what="two checkpoints")
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    for _, path in checkpoint.files(tmp_path / "mlruns" / "checkpoints" / run_id):
        path.write_bytes(b"not a checkpoint")
    result = oprl_cli("train", "--resume", run_id, "--tracking-uri", store)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("error: no readable checkpoint in ") and "unreadable" in line
    _, (run,) = all_runs(store)
    assert run.info.status == "KILLED"


def test_resume_refuses_what_it_cannot_continue(tmp_path):
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    assert oprl_cli(*train_cmd(store, "--set", "total_steps=300")).returncode == 0
    _, (run,) = all_runs(store)
    rid = run.info.run_id
    cases = [
        (["--resume", rid], "the run is FINISHED; nothing to resume"),
        (["--resume", "0123456789abcdef"], "unknown run id '0123456789abcdef'"),
        (["--resume", rid, "--env", "doom"], "that is a delivery run, not doom"),
        (["--resume", rid, "--gamma", "0.9"], "--resume continues a run with its own settings; drop --gamma"),
    ]
    for args, needle in cases:
        result = oprl_cli("train", *args, "--tracking-uri", store)
        assert result.returncode == 2, (args, result.stderr)
        (line,) = result.stderr.strip().splitlines()
        assert needle in line, line
    assert len(all_runs(store)[1]) == 1


def test_a_diverging_loss_fails_the_run_with_the_step_and_the_loss_named(tmp_path):
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    result = oprl_cli(*train_cmd(store, "--scheme", "main", "--set", "dqn.learning_rate=1e30"), timeout=300)
    assert result.returncode == 1 and "Traceback" not in result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("error: non-finite train/") and " at env step " in line and "FAILED" in line
    _, (run,) = all_runs(store)
    assert run.info.status == "FAILED" and "non-finite train/" in run.data.tags["error"]
    folder = Path(run.data.tags["checkpoint_dir"])
    step = int(line.split(" at env step ")[1].split(";")[0])
    for saved, path in checkpoint.files(folder):  # the checkpoints kept are from before the divergence
        assert saved < step
        checkpoint.load_latest(path.parent)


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
    return experiments, f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"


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

    again = oprl_cli(*sweep_cmd(store, experiments), timeout=300)
    assert again.returncode == 0, again.stderr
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

    again = oprl_cli(*sweep_cmd(store, experiments), timeout=300)
    assert again.returncode == 0, again.stderr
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

    again = oprl_cli(*cmd, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "2 finished (2 of them resumed), 2 skipped" in flat(again.stdout)
    assert sorted(by_hash(store).values()) == [["FINISHED"]] * 4  # resumed in the same runs: no duplicates


def test_a_sweep_rerun_resumes_children_left_running_by_a_killed_driver(tmp_path):
    experiments, store = checkpointing_sweep(tmp_path)
    proc = spawn(*sweep_cmd(store, experiments, "--only", "oprl"))  # main (3) + oprl (1)
    wait_for(lambda: len(checkpoints_of(tmp_path / "mlruns")) >= 2, what="two children's checkpoints")
    os.killpg(proc.pid, signal.SIGKILL)  # driver and children at once: nobody ends any run
    proc.wait()
    time.sleep(0.5)
    statuses = by_hash(store)
    assert ["RUNNING"] in statuses.values()
    again = oprl_cli(*sweep_cmd(store, experiments, "--only", "oprl"), timeout=300)
    assert again.returncode == 0, again.stderr
    assert sorted(by_hash(store).values()) == [["FINISHED"]] * 4
    parents = sorted((r.info.start_time, r.info.status) for r in all_runs(store)[1] if "sweep" in r.data.tags)
    assert [status for _, status in parents] == ["KILLED", "FINISHED"]  # the dead driver's sweep run ended


def _with(path, value):
    """experiments.toml with one key set (path = list of table keys)."""

    def edit(data):
        table = data
        for key in path[:-1]:
            table = table.setdefault(key, {})
        table[path[-1]] = value
        return data

    return edit


ALL = (["compare", "baselines"], ["train"], ["table"])
GRIDS = (["compare", "baselines"], ["table"])
BAD_EXPERIMENTS = [
    ("[delivery]\nseeds = [0, 1]\ngamma = = 0.9\n", "TOML syntax error", "line 3", ALL),
    (
        "[delivery.grids.main]\nscheme = 'main'\n[delivery.grids.main]\nscheme = 'oprl'\n",
        "TOML syntax error",
        "line 3",
        ALL,
    ),  # the same experiment (grid) name twice
    (
        _with(["delivery", "defaults", "gama"], 0.9),
        "unknown key 'gama'; did you mean 'gamma'?",
        "[delivery.defaults]",
        ALL,
    ),
    (_with(["delivery", "defaults", "gamma"], "high"), "gamma: expected float, got 'high'", "[delivery.defaults]", ALL),
    (_with(["delivery", "defaults", "gamma"], 1.5), "gamma: must be in (0, 1], got 1.5", "[delivery.defaults]", ALL),
    (
        _with(["delivery", "grids", "x"], {"scheme": "oprl", "set": {"scheme.oprl.retain": 500}}),
        "K must be < M",
        "[delivery.grids.x]",
        GRIDS,
    ),
    (
        _with(["delivery", "grids", "x"], {"scheme": "dynamic", "sweep": {"scheme.delta": [-1]}}),
        "scheme.delta: must be >= 0, got -1",
        "[delivery.grids.x]",
        GRIDS,
    ),
    (
        _with(["delivery", "grids", "x"], {"scheme": "fixed", "sweep": {"scheme.weights": [[0.5, 0.3, 0.2]]}}),
        "got 3 weights",
        "[delivery.grids.x]",
        GRIDS,
    ),
]


@pytest.mark.parametrize(("content", "needle", "where", "commands"), BAD_EXPERIMENTS)
def test_a_bad_experiments_file_is_one_line_naming_file_and_place_and_writes_nothing(
    tmp_path, content, needle, where, commands
):
    import tomllib

    import tomli_w

    bad = tmp_path / "experiments.toml"
    if callable(content):
        bad.write_text(tomli_w.dumps(content(tomllib.loads(EXPERIMENTS.read_text()))))
    else:
        bad.write_text(content)
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    for args in commands:
        out = ["--out", str(tmp_path / "r")] if args == ["table"] else []
        result = oprl_cli(*args, *out, "--experiments", str(bad), "--tracking-uri", store)
        assert result.returncode == 2, (args, result.stderr)
        (line,) = result.stderr.strip().splitlines()
        assert str(bad) in line and needle in line and where in line, (args, line)
    assert not (tmp_path / "mlruns").exists() and not (tmp_path / "r").exists()


def test_an_unwritable_store_directory_is_one_line(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")  # a file where the store's folder should go: no one can create it, root neither
    result = oprl_cli(*train_cmd(f"sqlite:///{blocker / 'mlruns' / 'mlflow.db'}"))
    assert result.returncode == 2
    (line,) = result.stderr.strip().splitlines()
    assert line == f"error: tracking store {blocker / 'mlruns'}: cannot create it (Not a directory)"


def test_vizdoom_missing_is_one_line_and_writes_nothing(tmp_path):
    shadow = tmp_path / "shadow" / "vizdoom"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError(\"No module named 'vizdoom'\")\n")
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    result = oprl_cli("train", "--env", "doom", "--tracking-uri", store, env={"PYTHONPATH": str(shadow.parent)})
    assert result.returncode == 2 and "Traceback" not in result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line == (
        "error: env 'doom' cannot be imported (No module named 'vizdoom'); "
        "install the project's dependencies: pip install -e ."
    )
    assert not (tmp_path / "mlruns").exists()


@pytest.mark.parametrize("command", ["train", "eval", "resume"])
def test_an_engine_that_fails_to_start_is_exit_1_with_its_message_and_writes_nothing(tmp_path, command):
    """Not bad input (exit 2) but a failure of the machine: a ViZDoom whose init() raises its own error, when
    a run starts, when a finished run is evaluated and when a killed run is resumed (both made here as a
    real MLflow run holding a Doom config.toml: the engine fails before anything else is read)."""
    from oprl_cli.config import RunConfig

    shadow = tmp_path / "shadow" / "vizdoom"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text(
        "class ViZDoomErrorException(Exception):\n    pass\n\n\n"
        "class DoomGame:\n"
        "    def load_config(self, path):\n        pass\n\n"
        "    def set_objects_info_enabled(self, on):\n        pass\n\n"
        "    def init(self):\n        raise ViZDoomErrorException('Could not initialize SDL video: no display')\n"
    )
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    args = ["train", "--env", "doom"]
    if command != "train":
        client = MlflowClient(store)
        run = client.create_run(client.create_experiment("oprl-doom"), tags={"env": "doom"})
        client.log_text(run.info.run_id, RunConfig(env="doom", learner="a2c").to_toml(), "config.toml")
        client.set_terminated(run.info.run_id, "FINISHED" if command == "eval" else "KILLED")
        args = ["eval", run.info.run_id] if command == "eval" else ["train", "--resume", run.info.run_id]
    env = {"PYTHONPATH": str(shadow.parent), "OPRL_CACHE": str(tmp_path / "cache")}
    result = oprl_cli(*args, "--tracking-uri", store, env=env)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line == (
        "error: env 'doom' failed to start: ViZDoomErrorException: Could not initialize SDL video: no display"
    )
    if command == "train":
        assert not (tmp_path / "mlruns").exists()
    else:  # the run is as it was: same status, no metric, no new artifact
        after = client.get_run(run.info.run_id)
        assert after.info.status == ("FINISHED" if command == "eval" else "KILLED") and not after.data.metrics
        assert [a.path for a in client.list_artifacts(run.info.run_id)] == ["config.toml"]


def test_a_corrupt_cached_scenario_is_rewritten_instead_of_crashing_the_engine(tmp_path):
    from envs.doom.env import DoomDefendLineAcidEnv
    from envs.doom.scenario import WAD_NAME, Scenario, build, generate

    cfg_path = build(Scenario(), tmp_path)
    wad = cfg_path.parent / WAD_NAME
    wad.write_bytes(b"PWAD" + b"\0" * 64)  # this WAD makes ViZDoom 1.3.2 segfault the whole process
    env = DoomDefendLineAcidEnv(cache_dir=tmp_path)
    env.reset(seed=0)
    env.close()
    assert wad.read_bytes() == generate(Scenario())[0]


def test_a_doom_run_resumes_from_its_checkpoint_with_fresh_episodes(tmp_path):
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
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

    resumed = oprl_cli("train", "--resume", run_id, "--tracking-uri", store, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED" and run.data.tags["resumed"] == f"{step};"
    loss_steps = [m.step for m in client.get_metric_history(run_id, "train/policy_loss")]
    assert loss_steps == sorted(set(loss_steps)) and loss_steps[-1] >= 4000 - 4  # each step logged once
    after = [m.value for m in client.get_metric_history(run_id, "balancer/iteration")][len(iterations) :]
    assert iterations and after and after[0] == iterations[-1] + 1  # OP-RL's state came back with the run
    assert "policy.pt" in {a.path for a in client.list_artifacts(run_id)}
