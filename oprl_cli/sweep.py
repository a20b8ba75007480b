"""Sweeps: an env's grids expanded into child runs, executed by a pluggable backend.

The driver creates the MLflow store, the experiment and a parent "sweep" run BEFORE any worker
starts (two processes creating a fresh store at once race on its schema), skips children whose
resolved config already has a FINISHED run (the `config_hash` tag), and hands the rest to the
backend. Every child goes through `runner.execute`, exactly like `oprl train`.

Backends: `LocalBackend` (a process pool on this machine) and `RayBackend` (plain `ray.remote` tasks on
a local Ray runtime or a cluster; not Ray Tune, so the parent/child runs and the live display stay ours).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue as queue_mod
import socket
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Protocol

from oprl_cli.config import ConfigError, RunConfig, from_toml
from oprl_cli.runner import execute, experiment_name
from oprl_cli.tracking import Tracker, is_remote

Event = dict[str, Any]
"""A message from a child: {"run": name, "kind": "start" | "progress", ...progress fields}."""


@dataclass(frozen=True)
class Child:
    grid: str
    cfg: RunConfig


@dataclass
class ChildResult:
    run_name: str
    grid: str
    status: str
    """FINISHED, FAILED or SKIPPED (an earlier FINISHED run has the same config hash)."""
    run_id: str | None = None
    error: str | None = None
    wall_seconds: float = 0.0


def usable_cores() -> int:
    return len(os.sched_getaffinity(0))


def run_child(payload: dict[str, Any], events: Any) -> ChildResult:
    """Run one child in a worker process (a top-level function, so spawn can pickle it)."""
    cfg = from_toml(payload["config"])
    name = cfg.run_name
    # several children share this machine: pinning their env workers would stack them on the first cores
    os.environ["OPRL_PIN_ENV_WORKERS"] = "1" if payload.get("pin", False) else "0"
    events.put(
        {"run": name, "kind": "start", "total_steps": cfg.total_steps, "pid": os.getpid(), "host": socket.gethostname()}
    )
    last = [0.0]

    def progress(p: dict[str, Any]) -> None:
        now = time.monotonic()
        if now - last[0] > 0.5 or p["env_steps"] >= p["total_steps"]:
            events.put({"run": name, "kind": "progress", **p})
            last[0] = now

    tracker = Tracker(payload["tracking_uri"])
    start = time.perf_counter()
    try:
        outcome = execute(cfg, tracker, payload["command"], payload["parent_run_id"], progress)
    except Exception as exc:  # recorded FAILED with its error by execute; the sweep goes on
        return ChildResult(
            name,
            payload["grid"],
            "FAILED",
            error=f"{type(exc).__name__}: {exc}",
            wall_seconds=time.perf_counter() - start,
        )
    return ChildResult(
        name,
        payload["grid"],
        "FINISHED",
        outcome.run_id,
        wall_seconds=outcome.wall_seconds,
    )


class Backend(Protocol):
    """Runs payloads with `run_child`, forwarding child events; yields results as they finish."""

    workers: int
    info: dict[str, Any]
    """Logged as params of the parent sweep run."""

    def run(self, payloads: list[dict[str, Any]], on_event: Callable[[Event], None]) -> Iterator[ChildResult]: ...

    def close(self) -> None: ...


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


class LocalBackend:
    """A process pool on this machine (spawn start method, one torch thread per worker)."""

    def __init__(self, workers: int | None = None):
        self.workers = workers or usable_cores()
        self.info = {"backend": "local"}

    def close(self) -> None:
        pass

    def run(self, payloads: list[dict[str, Any]], on_event: Callable[[Event], None]) -> Iterator[ChildResult]:
        ctx = mp.get_context("spawn")
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        with ctx.Manager() as manager:
            events = manager.Queue()
            with ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_init_worker) as pool:
                pin = self.workers == 1  # one child at a time owns the machine's cores
                pending = {pool.submit(run_child, {**p, "pin": pin}, events): p for p in payloads}
                while pending:
                    done, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                    _drain(events, on_event)
                    for future in done:
                        payload = pending.pop(future)
                        try:
                            yield future.result()
                        except BrokenProcessPool as exc:  # a worker process died (e.g. killed)
                            cfg = from_toml(payload["config"])
                            yield ChildResult(cfg.run_name, payload["grid"], "FAILED", error=f"worker died: {exc}")
                _drain(events, on_event)


RAY_INSTALL_HINT = "--backend ray needs Ray, an optional extra: pip install -e '.[ray]' (or pip install 'ray>=2.9')"
RAY_CONNECT_TIMEOUT_S = 5.0


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError(RAY_INSTALL_HINT) from None
    return ray


def _is_this_machine(host: str) -> bool:
    try:
        ip = socket.gethostbyname(host)
    except OSError:
        return False
    if ip.startswith("127.") or host in ("localhost", socket.gethostname()):
        return True
    try:
        mine = {a[4][0] for a in socket.getaddrinfo(socket.gethostname(), None)}
    except OSError:
        mine = set()
    return ip in mine


def _ray_child(payload: dict[str, Any], events: Any) -> ChildResult:
    """A Ray task: one child run, with as many torch threads as CPUs reserved for it."""
    import torch

    torch.set_num_threads(max(1, int(payload.get("cpus", 1))))
    return run_child(payload, events)


class RayBackend:
    """Children as plain Ray tasks (one `ray.remote` call each, `cpus_per_child` CPUs reserved).

    `address` (or RAY_ADDRESS) joins a running cluster (`ray start --head` ...); without one a local Ray
    runtime is started with this machine's usable cores and shut down by `close()`. Tasks are not retried
    (`max_retries=0`): a child whose worker dies is reported FAILED, its RUNNING run is closed as FAILED by
    the sweep, and rerunning the sweep runs it again (FINISHED children are skipped by config hash).
    """

    def __init__(self, address: str | None = None, cpus_per_child: float = 1.0, tracking_uri: str | None = None):
        if cpus_per_child <= 0:
            raise ConfigError(f"--cpus-per-child {cpus_per_child}: must be > 0")
        ray = _import_ray()
        self.address = address or os.environ.get("RAY_ADDRESS") or None
        self.cpus_per_child = cpus_per_child
        local_store = tracking_uri is not None and not is_remote(tracking_uri)
        if self.address and self.address not in ("local", "auto"):
            hostport = self.address.removeprefix("ray://")
            host, _, port = hostport.rpartition(":")
            if local_store and (self.address.startswith("ray://") or not _is_this_machine(host)):
                raise ConfigError(self._local_store_message(tracking_uri))
            try:
                socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT_S).close()
            except (OSError, ValueError) as exc:
                raise ConfigError(
                    f"--ray-address {self.address}: no Ray cluster answers there ({exc}); expected HOST:PORT of "
                    "a head node started with `ray start --head`"
                ) from None
        start = time.perf_counter()
        options: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}
        if self.address:
            ray.init(address=self.address, **options)
        else:
            ray.init(num_cpus=usable_cores(), include_dashboard=False, **options)
        self.startup_seconds = time.perf_counter() - start
        self.ray = ray
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        self.nodes = len(nodes)
        if local_store and len({n["NodeManagerAddress"] for n in nodes}) > 1:
            self.close()
            raise ConfigError(self._local_store_message(tracking_uri))
        cpus = ray.cluster_resources().get("CPU", 0.0)
        self.workers = max(1, int(cpus // cpus_per_child))
        self.info = {
            "backend": "ray",
            "ray_address": self.address or "local runtime",
            "ray_nodes": self.nodes,
            "ray_cpus": cpus,
            "cpus_per_child": cpus_per_child,
            "ray_startup_seconds": round(self.startup_seconds, 2),
        }

    def _local_store_message(self, uri: str) -> str:
        return (
            f"tracking store {uri} is on this machine's disk, which Ray workers on other machines cannot write; "
            "start an MLflow server (see README, 'Running on a cluster') and pass --tracking-uri http://HOST:5000"
        )

    def run(self, payloads: list[dict[str, Any]], on_event: Callable[[Event], None]) -> Iterator[ChildResult]:
        ray = self.ray
        from ray.util.queue import Queue

        events = Queue(actor_options={"num_cpus": 0})
        task = ray.remote(num_cpus=self.cpus_per_child, max_retries=0)(_ray_child)
        pending = {task.remote({**p, "cpus": self.cpus_per_child}, events): p for p in payloads}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0.2)
                _drain_ray(events, on_event)
                for ref in done:
                    payload = pending.pop(ref)
                    try:
                        yield ray.get(ref)
                    except ray.exceptions.RayError as exc:  # the worker died (killed, node lost, out of memory)
                        name = from_toml(payload["config"]).run_name
                        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                        yield ChildResult(name, payload["grid"], "FAILED", error=f"{type(exc).__name__}: {first}")
            _drain_ray(events, on_event)
        finally:
            for ref in pending:  # interrupted: KeyboardInterrupt inside each task, which ends its run KILLED
                ray.cancel(ref)
            if pending:
                ray.wait(list(pending), num_returns=len(pending), timeout=30)
            events.shutdown()

    def close(self) -> None:
        """Disconnect (and stop the runtime this backend started; a cluster keeps running)."""
        self.ray.shutdown()


def _drain_ray(events: Any, on_event: Callable[[Event], None]) -> None:
    n = events.qsize()
    if n:
        for event in events.get_nowait_batch(n):
            on_event(event)


def _drain(events: Any, on_event: Callable[[Event], None]) -> None:
    while True:
        try:
            on_event(events.get_nowait())
        except queue_mod.Empty:
            return


BACKENDS = ("local", "ray")


def finished_hashes(tracker: Tracker, env: str) -> dict[str, str]:
    """config_hash -> run id of every FINISHED run of the env's experiment."""
    out = {}
    for run in tracker.search_runs(experiment_name(env)):
        h = run.data.tags.get("config_hash")
        if run.info.status == "FINISHED" and h:
            out[h] = run.info.run_id
    return out


@dataclass
class SweepResult:
    parent_run_id: str
    results: list[ChildResult]
    wall_seconds: float

    @property
    def failed(self) -> list[ChildResult]:
        return [r for r in self.results if r.status == "FAILED"]


def run_sweep(
    name: str,
    env: str,
    budget: str,
    children: list[Child],
    tracker: Tracker,
    backend: Backend,
    command: str,
    on_event: Callable[[Event], None] = lambda e: None,
) -> SweepResult:
    """Run (or complete) a sweep: parent run first, FINISHED children skipped, the rest in the backend."""
    start = time.perf_counter()
    done = finished_hashes(tracker, env)
    parent = tracker.start_run(
        experiment_name(env),
        f"{env}__sweep__{name}__{budget}",
        {
            "sweep": name,
            "env": env,
            "budget": budget,
            "children": str(len(children)),
            "backend": backend.info["backend"],
        },
        {
            "workers": backend.workers,
            "seeds": sorted({c.cfg.seed for c in children}),
            "grids": sorted({c.grid for c in children}),
            **backend.info,
        },
    )
    results: list[ChildResult] = []
    payloads = []
    for child in children:
        h = child.cfg.config_hash
        if h in done:
            results.append(ChildResult(child.cfg.run_name, child.grid, "SKIPPED", done[h]))
            on_event({"run": child.cfg.run_name, "kind": "skipped"})
            continue
        payloads.append(
            {
                "config": child.cfg.to_toml(),
                "grid": child.grid,
                "parent_run_id": parent.run_id,
                "tracking_uri": tracker.uri,
                "command": command,
            }
        )
    try:
        for result in backend.run(payloads, on_event):
            results.append(result)
            on_event({"run": result.run_name, "kind": "end", "status": result.status})
    except KeyboardInterrupt:
        parent.finish("KILLED")
        raise
    # a child whose process died (killed, out of memory) cannot end its own run: close it here
    tracker.close_orphans(experiment_name(env), parent.run_id, "its process ended before the run did")
    order = {c.cfg.run_name: i for i, c in enumerate(children)}
    results.sort(key=lambda r: order.get(r.run_name, 0))
    _log_children(parent, results)
    wall = time.perf_counter() - start
    parent.log_metrics(
        {"perf/wall_seconds": wall, "sweep/failed": len([r for r in results if r.status == "FAILED"])}, 0
    )
    parent.finish("FAILED" if any(r.status == "FAILED" for r in results) else "FINISHED")
    return SweepResult(parent.run_id, results, wall)


def _log_children(parent: Any, results: list[ChildResult]) -> None:
    lines = ["run_name,grid,status,run_id,wall_seconds,error"]
    for r in results:
        error = (r.error or "").replace(",", ";").replace("\n", " ")
        lines.append(f"{r.run_name},{r.grid},{r.status},{r.run_id or ''},{r.wall_seconds:.1f},{error}")
    parent.log_text("\n".join(lines) + "\n", "children.csv")
