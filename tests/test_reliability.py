"""Faults with a real store that need no second process: refused resumes, a diverging run, bad
experiments files, an unwritable store, a missing or failing ViZDoom (exit code, one line, nothing
written). Signals, kill -9 and resumes across processes are in the slow tier (tests/slow/test_faults.py)."""

from pathlib import Path

import pytest
from conftest import all_runs, one_line_error, oprl, oprl_process, store_uri, train_cmd
from mlflow.tracking import MlflowClient

from oprl_cli import checkpoint


def test_resume_refuses_what_it_cannot_continue(store):
    assert oprl(*train_cmd(store, "--set", "total_steps=300")).returncode == 0
    _, (run,) = all_runs(store)
    rid = run.info.run_id
    cases = [
        (["--resume", rid], "the run is FINISHED; nothing to resume"),
        (["--resume", "0123456789abcdef"], "unknown run id '0123456789abcdef'"),
        (["--resume", rid, "--env", "doom"], "that is a delivery run, not doom"),
        (["--resume", rid, "--gamma", "0.9"], "--resume continues a run with its own settings; drop --gamma"),
    ]
    for args, needle in cases:
        line = one_line_error(oprl("train", *args, "--tracking-uri", store))
        assert needle in line, line
    assert len(all_runs(store)[1]) == 1


def test_a_diverging_loss_fails_the_run_with_the_step_and_the_loss_named(store):
    line = one_line_error(oprl(*train_cmd(store, "--scheme", "main", "--set", "dqn.learning_rate=1e30")), code=1)
    assert line.startswith("error: non-finite train/") and " at env step " in line and "FAILED" in line
    _, (run,) = all_runs(store)
    assert run.info.status == "FAILED" and "non-finite train/" in run.data.tags["error"]
    folder = Path(run.data.tags["checkpoint_dir"])
    step = int(line.split(" at env step ")[1].split(";")[0])
    for saved, path in checkpoint.files(folder):  # the checkpoints kept are from before the divergence
        assert saved < step
        checkpoint.load_latest(path.parent)


@pytest.mark.parametrize("args", [["compare", "baselines"], ["train"], ["table"]], ids=" ".join)
def test_a_bad_experiments_file_is_one_line_naming_file_and_place_and_writes_nothing(tmp_path, fresh_store, args):
    """Every command that reads experiments.toml maps its ConfigError to one line and writes nothing (each
    kind of bad file is asserted where it is read: test_config.py and test_sweep.py)."""
    bad = tmp_path / "experiments.toml"
    bad.write_text("[delivery]\nseeds = [0, 1]\ngamma = = 0.9\n")
    out = ["--out", str(tmp_path / "r")] if args == ["table"] else []
    line = one_line_error(oprl(*args, *out, "--experiments", str(bad), "--tracking-uri", fresh_store))
    assert str(bad) in line and "TOML syntax error" in line and "line 3" in line, line
    assert not (tmp_path / "mlruns").exists() and not (tmp_path / "r").exists()


def test_an_unwritable_store_directory_is_one_line(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")  # a file where the store's folder should go: no one can create it, root neither
    line = one_line_error(oprl(*train_cmd(f"sqlite:///{blocker / 'mlruns' / 'mlflow.db'}")))
    assert line == f"error: tracking store {blocker / 'mlruns'}: cannot create it (Not a directory)"


def test_vizdoom_missing_is_one_line_and_writes_nothing(tmp_path, fresh_store):
    """A missing package: the process boundary is the point (this process has ViZDoom imported)."""
    shadow = tmp_path / "shadow" / "vizdoom"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError(\"No module named 'vizdoom'\")\n")
    result = oprl_process(
        "train", "--env", "doom", "--tracking-uri", fresh_store, env={"PYTHONPATH": str(shadow.parent)}
    )
    line = one_line_error(result)
    assert line == (
        "error: env 'doom' cannot be imported (No module named 'vizdoom'); "
        "install the project's dependencies: pip install -e ."
    )
    assert not (tmp_path / "mlruns").exists()


@pytest.mark.parametrize("command", ["train", "eval", "resume"])
def test_an_engine_that_fails_to_start_is_exit_1_with_its_message_and_writes_nothing(tmp_path, command, store):
    """Not bad input (exit 2) but a failure of the machine: a ViZDoom whose init() raises its own error, when
    a run starts, when a finished run is evaluated and when a killed run is resumed (both made here as a
    real MLflow run holding a Doom config.toml: the engine fails before anything else is read). A stand-in
    package, so a process of its own."""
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
    args = ["train", "--env", "doom"]
    if command == "train":
        store = store_uri(tmp_path / "fresh")
    else:
        client = MlflowClient(store)
        run = client.create_run(client.create_experiment("oprl-doom"), tags={"env": "doom"})
        client.log_text(run.info.run_id, RunConfig(env="doom", learner="a2c").to_toml(), "config.toml")
        client.set_terminated(run.info.run_id, "FINISHED" if command == "eval" else "KILLED")
        args = ["eval", run.info.run_id] if command == "eval" else ["train", "--resume", run.info.run_id]
    env = {"PYTHONPATH": str(shadow.parent), "OPRL_CACHE": str(tmp_path / "cache")}
    line = one_line_error(oprl_process(*args, "--tracking-uri", store, env=env), code=1)
    assert line == (
        "error: env 'doom' failed to start: ViZDoomErrorException: Could not initialize SDL video: no display"
    )
    if command == "train":
        assert not (tmp_path / "fresh").exists()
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
