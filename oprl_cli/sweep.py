"""Sweeps: an env's grids expanded into child runs, executed by a pluggable backend.

The driver creates the MLflow store, the experiment and a parent "sweep" run BEFORE any worker
starts (two processes creating a fresh store at once race on its schema), skips children whose
resolved config already has a FINISHED run (the `config_hash` tag), and hands the rest to the
backend. Every child goes through `runner.execute`, exactly like `oprl train`.

Backends (`oprl_cli/backends/`): `LocalBackend` (worker processes on this machine) and `RayBackend` (plain
`ray.remote` tasks on a local Ray runtime or a cluster). Each payload carries the fingerprint of the code the
driver planned with (`backends.child.source_fingerprint`, taken when the sweep starts); a worker running other
code runs none of it, and its children are FAILED with that reason, so a rerun picks them up.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from oprl_cli.assemble import population_key
from oprl_cli.backends.child import Backend, ChildResult, Event, source_fingerprint
from oprl_cli.config import RunConfig
from oprl_cli.runner import experiment_name, experiment_note, process_identity, resumable, stale, store_runs_view
from oprl_cli.tracking import Tracker


@dataclass(frozen=True)
class Child:
    grid: str
    cfg: RunConfig


def finished_hashes(tracker: Tracker, env: str) -> dict[str, str]:
    """config_hash -> run id of every FINISHED run of the env's experiment."""
    return {h: run_id for h, (what, run_id) in child_states(tracker, env).items() if what == "finished"}


def child_states(tracker: Tracker, env: str) -> dict[str, tuple[str, str]]:
    """config_hash -> (what a sweep does with it, run id), from the runs already in the store:
    "finished" (skip it), "running" (its process is alive: skip it, never start a duplicate),
    "resume" (KILLED, or its process died: continue that run from its checkpoint). Hashes whose newest run
    FAILED with an error are absent: they get a new run."""
    newest: dict[str, Any] = {}
    finished: dict[str, str] = {}
    for run in tracker.search_runs(experiment_name(env)):
        h = run.data.tags.get("config_hash")
        if not h:
            continue
        if run.info.status == "FINISHED":
            finished[h] = run.info.run_id
        elif h not in newest or run.info.start_time > newest[h].info.start_time:
            newest[h] = run
    out = {h: ("finished", run_id) for h, run_id in finished.items()}
    for h, run in newest.items():
        if h in out:
            continue
        if resumable(run):
            out[h] = ("resume", run.info.run_id)
        elif run.info.status == "RUNNING":
            out[h] = ("running", run.info.run_id)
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
    population: int = 1,
) -> SweepResult:
    """Run (or complete) a sweep: parent run first, FINISHED children skipped, the rest in the backend,
    packed into populations of at most `population` children where they can share one (pack_populations)."""
    start = time.perf_counter()
    code = source_fingerprint()
    states = child_states(tracker, env)
    _close_dead_sweeps(tracker, env)
    parent = tracker.start_run(
        experiment_name(env),
        f"{env}__sweep__{name}__{budget}",
        {
            "sweep": name,
            "env": env,
            "budget": budget,
            "children": str(len(children)),
            "backend": backend.info["backend"],
            **process_identity(),
        },
        {
            "workers": backend.workers,
            "population": population,
            "seeds": sorted({c.cfg.seed for c in children}),
            "grids": sorted({c.grid for c in children}),
            **backend.info,
        },
        note=experiment_note(env),
    )
    store_runs_view(tracker, env)
    results: list[ChildResult] = []
    members: list[tuple[RunConfig, dict[str, Any]]] = []
    for child in children:
        what, run_id = states.get(child.cfg.config_hash, ("new", None))
        if what in ("finished", "running"):
            note = None if what == "finished" else "RUNNING in another live process; not started twice"
            results.append(ChildResult(child.cfg.run_name, child.grid, "SKIPPED", run_id, note))
            on_event({"run": child.cfg.run_name, "kind": "skipped"})
            continue
        members.append(
            (
                child.cfg,
                {
                    "config": child.cfg.to_toml(),
                    "grid": child.grid,
                    "resume_run_id": run_id if what == "resume" else None,
                    "cores": child.cfg.cores,  # what the backend places it by (RunConfig.cores)
                },
            )
        )
    common = {"parent_run_id": parent.run_id, "tracking_uri": tracker.uri, "command": command, "code": code}
    payloads = [
        # what the pack keeps busy: its members train in one process, in lockstep
        {**common, "members": pack, "cores": max(m["cores"] for m in pack)}
        for pack in pack_populations(members, population, backend.workers)
    ]
    resumed = sum(m["resume_run_id"] is not None for _, m in members)
    parent.set_tags({"resumed_children": str(resumed), "populations": str(len(payloads))})
    try:
        for result in backend.run(payloads, on_event):
            results.append(result)
            on_event({"run": result.run_name, "kind": "end", "status": result.status})
    except KeyboardInterrupt:
        _close_orphans(tracker, env, parent.run_id)
        _log_children(parent, results)
        parent.finish("KILLED")
        raise
    _close_orphans(tracker, env, parent.run_id)
    order = {c.cfg.run_name: i for i, c in enumerate(children)}
    results.sort(key=lambda r: order.get(r.run_name, 0))
    _log_children(parent, results)
    wall = time.perf_counter() - start
    parent.log_metrics(
        {"perf/wall_seconds": wall, "sweep/failed": len([r for r in results if r.status == "FAILED"])}, 0
    )
    parent.finish("FAILED" if any(r.status == "FAILED" for r in results) else "FINISHED")
    return SweepResult(parent.run_id, results, wall)


def pack_populations(
    members: list[tuple[RunConfig, dict[str, Any]]], cap: int, workers: int
) -> list[list[dict[str, Any]]]:
    """Children that can train as one population (the same `assemble.population_key`) in packs of at most
    `cap`, at least one pack per worker when there are enough of them (one population process per usable
    core), and as many packs as fill every worker in each wave (5 packs on 2 workers would leave one
    idle for the last wave; 6 smaller ones keep both busy), dealt round-robin so each pack mixes the
    grids (OP-RL members spread their WeightUpdates). Children without a key (A2C) and everything when
    `cap` is 1 run alone."""
    groups: dict[Any, list[dict[str, Any]]] = {}
    packs: list[list[dict[str, Any]]] = []
    for cfg, member in members:
        key = population_key(cfg) if cap > 1 else None
        if key is None:
            packs.append([member])
        else:
            groups.setdefault(key, []).append(member)
    for group in groups.values():
        n = max(-(-len(group) // cap), min(workers, len(group)))
        n = min(len(group), -(-n // workers) * workers)  # whole waves
        packs.extend(group[i::n] for i in range(n))
    return packs


def _close_dead_sweeps(tracker: Tracker, env: str) -> None:
    """A sweep parent whose driver was killed outright (kill -9, the machine's session ending) stays
    RUNNING; a rerun ends it KILLED. Only parents of THIS host whose driver pid is gone (`stale`): a
    driver elsewhere has no heartbeat to judge it by. Parents of code older than 2026-12-17 carry no pid
    and are left as they are."""
    for run in tracker.search_runs(experiment_name(env), "attributes.status = 'RUNNING'"):
        tags = run.data.tags
        if tags.get("sweep") and tags.get("mlflow.parentRunId") is None and "pid" in tags:
            if tags.get("host") == socket.gethostname() and stale(run):
                tracker.end_run(run.info.run_id, "KILLED", {"error": "its driver process ended before the sweep did"})


def _close_orphans(tracker: Tracker, env: str, parent_run_id: str) -> None:
    """A child whose process died (killed, out of memory) cannot end its own run: end it FAILED here,
    tagged so that a rerun resumes it from its checkpoint."""
    tracker.close_orphans(experiment_name(env), parent_run_id, "its process ended before the run did")


def _log_children(parent: Any, results: list[ChildResult]) -> None:
    lines = ["run_name,grid,status,run_id,wall_seconds,error"]
    for r in results:
        error = (r.error or "").replace(",", ";").replace("\n", " ")
        lines.append(f"{r.run_name},{r.grid},{r.status},{r.run_id or ''},{r.wall_seconds:.1f},{error}")
    parent.log_text("\n".join(lines) + "\n", "children.csv")
