"""The child side of a sweep, which every backend shares: a payload (one child, or a population of them)
run in a worker with `run_child`, its results, and the `Backend` protocol.

A payload carries its members' configs as TOML text (`config.from_toml`) and the fingerprint of the code
the driver planned with; a worker whose code differs runs none of it (`worker_code`)."""

from __future__ import annotations

import functools
import hashlib
import importlib
import importlib.util
import os
import pkgutil
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from oprl_cli.config import from_toml
from oprl_cli.runner import PopulationRun, execute_population
from oprl_cli.tracking import Tracker

Event = dict[str, Any]
"""A message from a child: {"run": name, "kind": "start" | "progress", ...progress fields}."""


@dataclass
class ChildResult:
    run_name: str
    grid: str
    status: str
    """FINISHED, FAILED, KILLED (interrupted; checkpoint saved) or SKIPPED (an earlier FINISHED run has the
    same config hash, or one is RUNNING in a live process)."""
    run_id: str | None = None
    error: str | None = None
    wall_seconds: float = 0.0
    resumed: bool = False
    """Continued from an earlier run's checkpoint (same MLflow run)."""


def usable_cores() -> int:
    return len(os.sched_getaffinity(0))


SOURCE_PACKAGES = ("oprl_cli", "envs")
FRONT_END = tuple(
    f"oprl_cli.{m}" for m in ("cli", "bench", "tables", "ui_check", "ablation", "archive", "collect", "sweep")
)
"""Modules no child runs (commands that plan sweeps or read results); `worker_code` imports all the others."""


def source_fingerprint() -> str:
    """A digest of every .py file of oprl's packages as they are on disk now (16 hex digits)."""
    digest = hashlib.sha256()
    for package in SOURCE_PACKAGES:
        spec = importlib.util.find_spec(package)
        assert spec is not None and spec.origin is not None  # (the packages are installed)
        root = Path(spec.origin).parent
        for path in sorted(root.rglob("*.py")):
            digest.update(f"{path.relative_to(root.parent)}\0".encode() + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


@functools.cache
def worker_code() -> str:
    """The fingerprint of the code this process runs children with, fixed at its first call: every module a
    child can need is imported then, so none is read later from a checkout edited meanwhile. (Lazily
    imported, an edited module met objects built by the old code: children of a sweep whose checkout
    changed under it failed with `'OPRLConfig' object has no attribute 'logit_bound'`.)"""
    before = source_fingerprint()
    for package in SOURCE_PACKAGES:
        for info in pkgutil.walk_packages(importlib.import_module(package).__path__, f"{package}."):
            if not info.name.startswith(FRONT_END):
                importlib.import_module(info.name)
    after = source_fingerprint()
    return after if after == before else f"{after} (changed while loading)"


def run_child(payload: dict[str, Any], events: Any) -> list[ChildResult]:
    """Run one payload in a worker process (a top-level function, so spawn can pickle it): its members
    (children) as one population, or a lone child; one result per member."""
    members = payload["members"]
    mine = worker_code()
    if payload.get("code", mine) != mine:  # planned by other code than this worker runs: run nothing
        error = (
            f"this worker's oprl source ({socket.gethostname()}, fingerprint {mine}) is not the sweep driver's "
            f"({payload['code']}): the checkout changed after the sweep started, or this node has other code; "
            "rerun the sweep (FINISHED children are skipped, the others resume), and run long sweeps from a "
            "checkout that stays put (e.g. `git worktree add`)"
        )
        return [ChildResult(name, grid, "FAILED", error=error) for name, grid in payload_names(payload)]
    cfgs = []
    for member in members:
        # its torch threads as configured: the run's numbers depend on them, not on how the sweep placed it
        cfgs.append(from_toml(member["config"]))
    # several children share this machine: pinning their env workers would stack them on the first cores
    os.environ["OPRL_PIN_ENV_WORKERS"] = "1" if payload.get("pin", False) else "0"
    runs = []
    for cfg, member in zip(cfgs, members, strict=True):
        events.put(
            {
                "run": cfg.run_name,
                "kind": "start",
                "total_steps": cfg.total_steps,
                "pid": os.getpid(),
                "host": socket.gethostname(),
            }
        )
        runs.append(PopulationRun(cfg, _progress_events(events, cfg.run_name), member.get("resume_run_id")))
    start = time.perf_counter()
    try:
        tracker = Tracker(payload["tracking_uri"])
        outcomes = execute_population(runs, tracker, payload["command"], payload["parent_run_id"])
    except KeyboardInterrupt as exc:  # SIGINT/SIGTERM: every member saved a checkpoint and ended KILLED
        wall = time.perf_counter() - start
        return [
            ChildResult(c.run_name, m["grid"], "KILLED", None, str(exc), wall)
            for c, m in zip(cfgs, members, strict=True)
        ]
    except Exception as exc:  # recorded FAILED with its error by execute_population; the sweep goes on
        error, wall = f"{type(exc).__name__}: {exc}", time.perf_counter() - start
        return [
            ChildResult(c.run_name, m["grid"], "FAILED", error=error, wall_seconds=wall)
            for c, m in zip(cfgs, members, strict=True)
        ]
    results = []
    for cfg, member, outcome in zip(cfgs, members, outcomes, strict=True):
        if isinstance(outcome, BaseException):
            error = f"{type(outcome).__name__}: {outcome}"
            results.append(ChildResult(cfg.run_name, member["grid"], "FAILED", error=error))
        else:
            results.append(
                ChildResult(
                    cfg.run_name,
                    member["grid"],
                    "FINISHED",
                    outcome.run_id,
                    wall_seconds=outcome.wall_seconds,
                    resumed=member.get("resume_run_id") is not None,
                )
            )
    return results


def _progress_events(events: Any, name: str) -> Callable[[dict[str, Any]], None]:
    last = [0.0]

    def progress(p: dict[str, Any]) -> None:
        now = time.monotonic()
        if now - last[0] > 0.5 or p["env_steps"] >= p["total_steps"]:
            events.put({"run": name, "kind": "progress", **p})
            last[0] = now

    return progress


def payload_names(payload: dict[str, Any]) -> list[tuple[str, str]]:
    """(run name, grid) of each member of a payload."""
    return [(from_toml(m["config"]).run_name, m["grid"]) for m in payload["members"]]


class Backend(Protocol):
    """Runs payloads with `run_child`, forwarding child events; yields results as they finish."""

    workers: int
    info: dict[str, Any]
    """Logged as params of the parent sweep run."""

    def run(self, payloads: list[dict[str, Any]], on_event: Callable[[Event], None]) -> Iterator[ChildResult]: ...

    def close(self) -> None: ...
