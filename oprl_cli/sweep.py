"""Sweeps: an env's grids expanded into child runs, executed by a pluggable backend.

The driver creates the MLflow store, the experiment and a parent "sweep" run BEFORE any worker
starts (two processes creating a fresh store at once race on its schema), skips children whose
resolved config already has a FINISHED run (the `config_hash` tag), and hands the rest to the
backend. Every child goes through `runner.execute`, exactly like `oprl train`.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_mod
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Protocol

from oprl_cli.config import RunConfig, from_toml
from oprl_cli.runner import execute, experiment_name
from oprl_cli.tracking import Tracker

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
    events.put({"run": name, "kind": "start", "total_steps": cfg.total_steps})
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

    def run(self, payloads: list[dict[str, Any]], on_event: Callable[[Event], None]) -> Iterator[ChildResult]: ...


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


class LocalBackend:
    """A process pool on this machine (spawn start method, one torch thread per worker)."""

    def __init__(self, workers: int | None = None):
        self.workers = workers or usable_cores()

    def run(self, payloads: list[dict[str, Any]], on_event: Callable[[Event], None]) -> Iterator[ChildResult]:
        ctx = mp.get_context("spawn")
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        with ctx.Manager() as manager:
            events = manager.Queue()
            with ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_init_worker) as pool:
                pending = {pool.submit(run_child, p, events): p for p in payloads}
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


def _drain(events: Any, on_event: Callable[[Event], None]) -> None:
    while True:
        try:
            on_event(events.get_nowait())
        except queue_mod.Empty:
            return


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
            "backend": type(backend).__name__,
        },
        {
            "workers": backend.workers,
            "seeds": sorted({c.cfg.seed for c in children}),
            "grids": sorted({c.grid for c in children}),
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
