"""The Ray backend and remote tracking with the real components, on this machine only: a real
`mlflow server` (SQLite backend, artifacts proxied, in a temp dir, bound to 127.0.0.1) and a real Ray
runtime started with `ray start --head` (Ray registers its node under the machine's own address, not
127.0.0.1: ray-project/ray#26293). Everything is shut down at the end."""

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from conftest import flat, oprl_cli
from mlflow.tracking import MlflowClient
from test_sweep import tiny_experiments

from oprl_cli.config import expand
from oprl_cli.sweep import Child, RayBackend, run_sweep
from oprl_cli.tracking import Tracker

pytest.importorskip("ray")
BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A real MLflow tracking server on loopback; its URI."""
    root = tmp_path_factory.mktemp("mlflow_server")
    port = free_port()
    log = open(root / "server.log", "w")
    proc = subprocess.Popen(
        [
            str(BIN / "mlflow"),
            "server",
            "--backend-store-uri",
            f"sqlite:///{root / 'mlflow.db'}",
            "--artifacts-destination",
            str(root / "artifacts"),
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--workers",
            "1",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        # no GenAI job runners (about ten extra processes of ~240 MB each that oprl never uses)
        env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"},
    )
    uri = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 90
    while True:
        try:
            with urllib.request.urlopen(uri + "/health", timeout=2) as resp:
                if resp.read().strip() == b"OK":
                    break
        except OSError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"mlflow server did not start: {(root / 'server.log').read_text()[-2000:]}")
        time.sleep(0.5)
    yield uri
    os.killpg(proc.pid, signal.SIGTERM)
    proc.wait(timeout=30)


@pytest.fixture(scope="module")
def ray_head():
    """A real Ray runtime started the way a cluster's head node is (2 CPUs); its address."""
    port = free_port()
    start = [str(BIN / "ray"), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port)]
    start += ["--num-cpus", "2", "--include-dashboard", "false", "--disable-usage-stats"]
    subprocess.run(start, check=True, capture_output=True, timeout=120)
    yield f"127.0.0.1:{port}"
    subprocess.run([str(BIN / "ray"), "stop", "--force"], capture_output=True, timeout=120)


def children_runs(client, parent_id):
    exp = client.get_experiment_by_name("oprl-delivery")
    return client.search_runs([exp.experiment_id], f"tags.`mlflow.parentRunId` = '{parent_id}'")


def test_a_ray_sweep_against_a_tracking_server_then_a_table_from_it(tmp_path, server, ray_head):
    experiments = tiny_experiments(tmp_path / "experiments.toml", seeds=(0,))
    sweep = ["compare", "baselines", "--backend", "ray", "--ray-address", ray_head, "--tracking-uri", server]
    sweep += ["--budget", "tiny", "--only", "main", "--only", "oprl", "--experiments", str(experiments)]
    first = oprl_cli(*sweep, timeout=300)
    assert first.returncode == 0, first.stderr + first.stdout
    assert "4 finished (0 of them resumed), 0 skipped" in flat(first.stdout) and "Ray (" in first.stdout

    client = MlflowClient(server)
    exp = client.get_experiment_by_name("oprl-delivery")
    (parent,) = client.search_runs([exp.experiment_id], "tags.sweep = 'baselines'")
    assert parent.info.status == "FINISHED" and parent.data.params["backend"] == "ray"
    kids = children_runs(client, parent.info.run_id)
    assert sorted(r.info.run_name for r in kids) == [
        "delivery__main__gamma0.95__s0",
        "delivery__main__gamma0.99__s0",
        "delivery__main__gamma0.9__s0",
        "delivery__oprl__M12-K6__s0",
    ]
    for run in kids:
        assert run.info.status == "FINISHED"
        assert "eval/deliveries" in run.data.metrics and "train/loss" in run.data.metrics
        assert client.get_metric_history(run.info.run_id, "rollout/deliveries")
        artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
        assert {"config.toml", "command.txt", "policy.pt", "eval_trace.csv"} <= artifacts
        if run.data.tags["scheme"] == "oprl":
            assert "weight_net.pt" in artifacts
    # the artifacts really are on the server's side (proxied), readable by any client
    policy = Tracker(server).download_torch(kids[0].info.run_id, "policy.pt")
    assert policy

    table = oprl_cli(
        "table",
        "--budget",
        "tiny",
        "--tracking-uri",
        server,
        "--out",
        str(tmp_path / "results"),
        "--experiments",
        str(experiments),
    )
    assert table.returncode == 0, table.stderr + table.stdout
    assert (tmp_path / "results" / "delivery" / "table1.md").exists()
    readme = (tmp_path / "results" / "delivery" / "README.md").read_text()
    assert f"tracking store: {server}" in readme and "seeds found: 0" in readme

    again = oprl_cli(*sweep, timeout=300)
    assert again.returncode == 0 and "0 finished (0 of them resumed), 4 skipped" in flat(again.stdout)
    assert len(children_runs(client, parent.info.run_id)) == 4


def test_a_killed_ray_worker_fails_its_child_only_and_a_rerun_completes(tmp_path, server, ray_head):
    experiments = tiny_experiments(tmp_path / "experiments.toml", seeds=(0, 1), steps=3000)
    children = [Child(g, c) for g, c in expand("delivery", "tiny", only=["main"], experiments=experiments)]
    tracker = Tracker(server)
    killed = {}

    def kill_first_child(event):
        if event["kind"] == "start" and not killed:
            killed[event["run"]] = event["pid"]
            os.kill(event["pid"], signal.SIGKILL)

    backend = RayBackend(ray_head, 1.0, server)
    try:
        first = run_sweep("baselines", "delivery", "tiny", children, tracker, backend, "test", kill_first_child)
    finally:
        backend.close()
    (victim,) = killed
    status = {r.run_name: r.status for r in first.results}
    assert status.pop(victim) == "FAILED" and set(status.values()) == {"FINISHED"} and len(status) == 5
    (failure,) = first.failed
    assert "Worker" in failure.error or "died" in failure.error.lower(), failure.error

    client = MlflowClient(server)
    runs = children_runs(client, first.parent_run_id)
    assert not [r for r in runs if r.info.status == "RUNNING"]  # the killed child's run was closed
    assert all(r.info.status == "FAILED" for r in runs if r.info.run_name == victim)

    backend = RayBackend(ray_head, 1.0, server)
    try:
        second = run_sweep("baselines", "delivery", "tiny", children, tracker, backend, "test")
    finally:
        backend.close()
    status = {r.run_name: r.status for r in second.results}
    assert status.pop(victim) == "FINISHED" and set(status.values()) == {"SKIPPED"}
    exp = client.get_experiment_by_name("oprl-delivery")
    finished = client.search_runs([exp.experiment_id], "attributes.status = 'FINISHED' and tags.seed != ''")
    hashes = [r.data.tags["config_hash"] for r in finished if "config_hash" in r.data.tags]
    assert len(hashes) == len(set(hashes))  # no finished child duplicated
    assert {c.cfg.config_hash for c in children} <= set(hashes)


def test_an_unreachable_tracking_server_is_one_line_within_seconds(tmp_path):
    dead = f"http://127.0.0.1:{free_port()}"
    for args in (["table"], ["runs"], ["train", "--set", "total_steps=100"], ["eval", "abc"]):
        start = time.monotonic()
        result = oprl_cli(*args, "--tracking-uri", dead, "--out", str(tmp_path)) if args == ["table"] else None
        result = result or oprl_cli(*args, "--tracking-uri", dead)
        assert time.monotonic() - start < 20
        assert result.returncode == 2, (args, result.stderr)
        assert result.stderr.strip() == (
            f"error: tracking server {dead} is unreachable ([Errno 111] Connection refused); "
            "start it or fix --tracking-uri"
        )
    assert not list(tmp_path.iterdir())


def test_ray_refuses_a_local_store_for_a_remote_cluster(tmp_path):
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    result = oprl_cli(
        "compare", "baselines", "--backend", "ray", "--ray-address", "203.0.113.7:6379", "--tracking-uri", store
    )
    assert result.returncode == 2
    assert "is on this machine's disk, which Ray workers on other machines cannot write" in result.stderr
    assert "--tracking-uri http://HOST:5000" in result.stderr and "Traceback" not in result.stderr


def test_without_ray_installed_the_ray_backend_says_how_to_install_it(tmp_path):
    shadow = tmp_path / "shadow" / "ray"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError('ray is not installed')\n")
    store = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    result = oprl_cli(
        "compare", "baselines", "--backend", "ray", "--tracking-uri", store, env={"PYTHONPATH": str(shadow.parent)}
    )
    assert result.returncode == 2
    assert result.stderr.strip() == (
        "error: --backend ray needs Ray, an optional extra: pip install -e '.[ray]' (or pip install 'ray>=2.9')"
    )
