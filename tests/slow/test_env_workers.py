"""A Doom run that loses an env worker ends cleanly (issue 38), with real processes, real ViZDoom engines and a
real store: SIGTERM to the run's whole process group (as `timeout`, systemd or SLURM send it), kill -9 of one env
worker, kill -9 of one engine. Each run ends (a subprocess timeout bounds the wait), KILLED or FAILED in the
store, nothing of it left running, and `--resume` finishes it. And, in this process, 40 kills of an engine at a
random moment of its stepping: each ends the step, whether the worker reports it or hangs on the dead engine.

A run's processes are found by a marker in their environment, which its workers and their engines inherit:
other tests of the tier run ViZDoom engines of their own at the same time."""

import functools
import os
import random
import signal
import threading
import uuid
from pathlib import Path

import numpy as np
import pytest
from conftest import EXPERIMENTS, all_runs, oprl, store_uri
from test_faults import checkpoints_of, spawn, wait_for

from oprl_cli import vec_env
from oprl_cli.experiments import resolve
from oprl_cli.stops import EnvWorkerDied
from oprl_cli.tracking import PROCESS_DIED
from oprl_cli.vec_env import ProcVecEnv

MARK = "OPRL_TEST_RUN"

# One worker runs these in turn (each run's 2 workers and 4 engines fill the cores).
pytestmark = pytest.mark.xdist_group("env_workers")

# main-only A2C on 4 envs over 2 workers, a checkpoint every 400 env steps: the fault comes right after the
# first checkpoint, well before the 4,000 steps are done (about 12 s more here, alone)
SETS = ["total_steps=4000", "n_envs=4", "env_workers=2", "eval_episodes=1", "log_interval=200"]
SETS += ["doom.scenario.episode_steps=100", "checkpoint.every_steps=400"]


def processes_of(mark: str) -> dict[int, str]:
    """pid -> command line of every live process whose environment carries `mark` (zombies have none)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            environ = (entry / "environ").read_bytes().split(b"\0")
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:  # gone, or not ours
            continue
        if f"{MARK}={mark}".encode() in environ:
            found[int(entry.name)] = cmdline
    return found


def engines(procs: dict[int, str]) -> list[int]:
    return [pid for pid, cmd in procs.items() if "vizdoom" in cmd.split(" ")[0]]


def workers(procs: dict[int, str]) -> list[int]:
    return [pid for pid, cmd in procs.items() if "spawn_main" in cmd]


def gone(mark: str) -> bool:
    """No worker or engine carrying `mark` is left (a resource tracker may be: the first worker started this
    test process's, which carries that worker's mark)."""
    procs = processes_of(mark)
    return not workers(procs) and not engines(procs)


def started(tmp_path):
    """A Doom run under way with its workers and engines up, past its first checkpoint: (process, store,
    run id, marker)."""
    store, mark = store_uri(tmp_path / "mlruns"), uuid.uuid4().hex
    args = ["train", "--env", "doom", "--scheme", "main", "--tracking-uri", store, "--experiments", str(EXPERIMENTS)]
    proc = spawn(*args, *[x for item in SETS for x in ("--set", item)], env={**os.environ, MARK: mark})
    (run_id,) = wait_for(lambda: checkpoints_of(tmp_path / "mlruns"), timeout=300, what="a first checkpoint")
    procs = processes_of(mark)
    assert len(workers(procs)) == 2 and len(engines(procs)) == 4, procs  # one engine an env
    return proc, store, run_id, mark


def ended(proc, mark, code):
    """The run's process exited with `code` and one `error:` line, and nothing of the run is left running."""
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    assert "Traceback" not in err, err
    wait_for(lambda: not processes_of(mark), timeout=30, what="the run's workers and engines to be gone")
    return err.strip().splitlines()[-1]


def resumes(store, run_id):
    result = oprl("train", "--resume", run_id, "--tracking-uri", store)
    assert result.returncode == 0, result.output
    _, runs = all_runs(store, "oprl-doom")
    assert [(r.info.run_id, r.info.status) for r in runs] == [(run_id, "FINISHED")]


def test_sigterm_to_the_whole_group_ends_the_run_killed_and_leaves_no_engine(tmp_path):
    proc, store, run_id, mark = started(tmp_path)
    os.killpg(proc.pid, signal.SIGTERM)  # what `timeout` sends: the trainer's group (its workers lead their own)
    line = ended(proc, mark, 130)
    assert line.startswith("error: SIGTERM at env step ") and f"run {run_id} marked KILLED" in line, line
    _, (run,) = all_runs(store, "oprl-doom")
    assert run.info.status == "KILLED"
    resumes(store, run_id)


@pytest.mark.parametrize("victim", ["worker", "engine"])
def test_kill_9_of_a_worker_or_an_engine_fails_the_run_resumably_and_leaves_no_engine(tmp_path, victim):
    proc, store, run_id, mark = started(tmp_path)
    procs = processes_of(mark)
    pid = (workers if victim == "worker" else engines)(procs)[0]
    os.kill(pid, signal.SIGKILL)
    line = ended(proc, mark, 1)
    assert line.startswith("error: env worker ") and f"run {run_id} marked FAILED" in line, line
    if victim == "worker":
        assert "was killed by SIGKILL" in line, line
    assert f"resume with: oprl train --resume {run_id}" in line, line
    _, (run,) = all_runs(store, "oprl-doom")
    assert run.info.status == "FAILED" and run.data.tags[PROCESS_DIED] == "true", run.data.tags
    resumes(store, run_id)


def test_every_kill_of_a_stepping_engine_ends_the_step_with_env_worker_died(capsys, monkeypatch):
    """A ViZDoom engine SIGKILLed at a random moment of stepping, 40 times: each time the step raises
    EnvWorkerDied and nothing of the worker is left. Most kills the worker reports (the engine call
    raised); a few leave it blocked for good on the dead engine's message-queue lock, and the trainer
    kills it after ENGINE_GRACE_S (docs/decisions.md, ViZDoom). The split is printed (-s)."""
    cfg = resolve("doom", "quick", {"n_envs": 2, "env_workers": 1}, EXPERIMENTS)
    rng = random.Random(0)
    split = {"reported": 0, "hung": 0}
    for trial in range(40):
        mark = uuid.uuid4().hex
        monkeypatch.setenv(MARK, mark)  # this process's /proc environ keeps its start's: only the worker's has it
        venv = ProcVecEnv(cfg, 2, 1)
        venv.reset(seed=trial)
        (worker,) = venv.procs
        engine = vec_env._children(worker.pid)[0]
        killer = threading.Timer(rng.uniform(0.05, 0.5), os.kill, (engine, signal.SIGKILL))
        killer.start()
        with pytest.raises(EnvWorkerDied, match=rf"^env worker 0 \(pid {worker.pid}\)") as died:
            while True:
                venv.step(np.zeros(2, np.int64))
        killer.join()
        venv.close()
        split["hung" if "gave no reply" in str(died.value) else "reported"] += 1
        assert not worker.is_alive()
        wait_for(functools.partial(gone, mark), timeout=30, what="the worker and its engines to be gone")
    with capsys.disabled():
        print(f"\n40 engine kills: {split['reported']} reported by the worker, {split['hung']} hung and killed")
