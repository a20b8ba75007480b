"""Sweeps: an env's grids expanded into child runs, executed by a pluggable backend.

The driver creates the MLflow store, the experiment and a parent "sweep" run BEFORE any worker
starts (two processes creating a fresh store at once race on its schema), skips children whose
resolved config already has a FINISHED run (the `config_hash` tag), and hands the rest to the
backend. Every child goes through `runner.execute`, exactly like `oprl train`.

Backends: `LocalBackend` (a process pool on this machine) and `RayBackend` (plain `ray.remote` tasks on
a local Ray runtime or a cluster; not Ray Tune, so the parent/child runs and the live display stay ours).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import multiprocessing as mp
import multiprocessing.connection as mp_connection
import os
import signal
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

from oprl_cli.config import ConfigError, RunConfig, from_toml
from oprl_cli.runner import (
    PopulationRun,
    execute_population,
    experiment_name,
    experiment_note,
    resumable,
    store_runs_view,
)
from oprl_cli.tracking import Tracker, is_remote
from oprl_cli.trainer import population_key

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
    """FINISHED, FAILED, KILLED (interrupted; checkpoint saved) or SKIPPED (an earlier FINISHED run has the
    same config hash, or one is RUNNING in a live process)."""
    run_id: str | None = None
    error: str | None = None
    wall_seconds: float = 0.0
    resumed: bool = False
    """Continued from an earlier run's checkpoint (same MLflow run)."""


def usable_cores() -> int:
    return len(os.sched_getaffinity(0))


def run_child(payload: dict[str, Any], events: Any) -> list[ChildResult]:
    """Run one payload in a worker process (a top-level function, so spawn can pickle it): its members
    (children) as one population, or a lone child; one result per member."""
    members = payload["members"]
    cfgs = []
    for member in members:
        cfg = from_toml(member["config"])
        # torch threads are operational (not in the config hash): never more than the CPUs this child has
        cfgs.append(dataclasses.replace(cfg, torch_threads=min(cfg.torch_threads, max(1, int(payload.get("cpus", 1))))))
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


class _Pipe:
    """`events.put` over a child's own connection: a child killed mid-send cannot block the others
    (a shared queue's lock could stay taken)."""

    def __init__(self, conn: Any):
        self.conn = conn

    def put(self, event: Event) -> None:
        self.conn.send(event)


def _slot_process(conn: Any) -> None:
    """A worker process of the local backend: runs the children it is sent, one at a time, until told to stop.
    Its events and results go over its own pipe, so a worker killed mid-send blocks no one else."""
    import torch

    torch.set_num_threads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # between children; the trainer installs its own handlers
    events = _Pipe(conn)
    while True:
        try:
            payload = conn.recv()
        except (EOFError, OSError):
            return
        if payload is None:
            return
        try:
            results = run_child(payload, events)
        except KeyboardInterrupt:  # interrupted before its runs existed
            results = [ChildResult(n, g, "KILLED", error="interrupted") for n, g in payload_names(payload)]
        events.put({"kind": "result", "results": results})


@dataclass
class _Slot:
    proc: Any
    conn: Any
    payload: dict[str, Any] | None = None


class LocalBackend:
    """Children on this machine in `workers` spawned worker processes (one torch thread each), each with a
    pipe of its own: a worker that dies (kill -9, out of memory) fails only the child it was running, a new
    worker takes its place, and the other children go on.

    Interrupted (Ctrl-C, or SIGTERM to the driver), it starts no more children, asks the running ones to
    stop (SIGTERM: each saves a checkpoint and ends its run KILLED), waits for them, then re-raises."""

    STOP_GRACE_S = 120.0
    """How long stopping children get to checkpoint before they are killed."""

    def __init__(self, workers: int | None = None):
        self.workers = workers or usable_cores()
        self.info = {"backend": "local"}

    def close(self) -> None:
        pass

    def run(self, payloads: list[dict[str, Any]], on_event: Callable[[Event], None]) -> Iterator[ChildResult]:
        ctx = mp.get_context("spawn")
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        pin = self.workers == 1  # one child at a time owns the machine's cores
        cpus = max(1, usable_cores() // self.workers)
        queue = [{**p, "pin": pin, "cpus": cpus} for p in payloads]
        slots: list[_Slot] = []
        try:
            yield from self._loop(ctx, queue, slots, on_event)
        finally:  # normal end, or closed early because the consumer raised
            self._stop(slots)

    def _start(self, ctx: Any) -> _Slot:
        parent_conn, child_conn = ctx.Pipe()
        proc = ctx.Process(target=_slot_process, args=(child_conn,), daemon=False)
        proc.start()
        child_conn.close()
        return _Slot(proc, parent_conn)

    @staticmethod
    def _assign(slot: _Slot, queue: list[dict[str, Any]]) -> bool:
        payload = queue.pop(0)
        try:
            slot.conn.send(payload)
        except (BrokenPipeError, OSError):
            queue.insert(0, payload)
            slot.proc.join(5)
            return False
        slot.payload = payload
        return True

    @staticmethod
    def _ask_to_stop(slots: list[_Slot]) -> None:
        """SIGTERM to every worker running a child: it checkpoints and ends the child's run KILLED."""
        for slot in slots:
            if slot.payload is not None and slot.proc.is_alive():
                os.kill(slot.proc.pid, signal.SIGTERM)

    def _stop(self, slots: list[_Slot]) -> None:
        self._ask_to_stop(slots)
        for slot in slots:
            if slot.payload is None:
                try:
                    slot.conn.send(None)
                except (BrokenPipeError, OSError):
                    pass
        for slot in slots:
            slot.proc.join(self.STOP_GRACE_S)
            if slot.proc.is_alive():
                slot.proc.kill()
                slot.proc.join()
            slot.conn.close()
        slots.clear()

    def _loop(self, ctx: Any, queue: list[dict[str, Any]], slots: list[_Slot], on_event) -> Iterator[ChildResult]:
        interrupted = False
        deadline = float("inf")
        while (queue and not interrupted) or any(s.payload is not None for s in slots):
            try:
                for slot in list(slots):
                    if slot.payload is None and queue and not interrupted and not self._assign(slot, queue):
                        slots.remove(slot)  # an idle worker that died: its payload went back to the queue
                while queue and not interrupted and len(slots) < self.workers:
                    slot = self._start(ctx)
                    slots.append(slot)
                    if not self._assign(slot, queue):  # a worker that dies at once: fail the child, not loop
                        slots.remove(slot)
                        yield from self._died(queue.pop(0), slot.proc.exitcode)
                busy = {s.conn: s for s in slots if s.payload is not None}
                for ready in mp_connection.wait(list(busy), timeout=0.2):
                    slot = busy[ready]
                    conn = slot.conn
                    try:
                        while conn.poll():
                            message = conn.recv()
                            if message.get("kind") == "result":
                                slot.payload = None
                                yield from message["results"]
                                break
                            on_event(message)
                    except Exception:  # EOF: the worker died (its pipe closed, or a message was cut off)
                        slot.proc.join()
                        slots.remove(slot)
                        conn.close()
                        assert slot.payload is not None  # busy: cleared only by its result, which breaks out
                        yield from self._died(slot.payload, slot.proc.exitcode)
                if interrupted and time.monotonic() > deadline:
                    for slot in slots:
                        slot.proc.kill()
            except KeyboardInterrupt:
                if interrupted:
                    continue  # already stopping: wait for the children's checkpoints
                interrupted, deadline = True, time.monotonic() + self.STOP_GRACE_S
                queue.clear()
                self._ask_to_stop(slots)
        if interrupted:
            raise KeyboardInterrupt

    @staticmethod
    def _died(payload: dict[str, Any], exitcode: int | None) -> list[ChildResult]:
        """Every member of a payload whose process died (a population dies whole; a rerun resumes each)."""
        how = f"killed by signal {-exitcode}" if exitcode and exitcode < 0 else f"exit code {exitcode}"
        error = f"child process died ({how}) before reporting"
        return [ChildResult(name, grid, "FAILED", error=error) for name, grid in payload_names(payload)]


RAY_INSTALL_HINT = "--backend ray needs Ray, an optional extra: pip install -e '.[ray]' (or pip install 'ray>=2.52')"
RAY_TOKEN_HINT = (
    "put the head's token (`ray get-auth-token` on the head) in ~/.ray/auth_token, or in a file named by "
    "RAY_AUTH_TOKEN_PATH, or set RAY_AUTH_TOKEN"
)
RAY_CONNECT_TIMEOUT_S = 5.0


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError(RAY_INSTALL_HINT) from None
    return ray


@contextlib.contextmanager
def _native_stderr_dropped_on(error: type[BaseException]) -> Iterator[None]:
    """Hold what native code writes to fd 2 inside the block and write it out afterwards, unless the block
    raised `error`, which the caller turns into its one-line message: Ray's C++ GCS client logs a warning
    line of its own before it raises AuthenticationError for a wrong token. Only for connecting to a running
    cluster: processes started inside the block would inherit the held file as their stderr."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        dropped = False
        try:
            yield
        except error:
            dropped = True
            raise
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if not dropped:
                held.seek(0)
                os.write(2, held.read())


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


class _RayEvents:
    """Fire-and-forget sends to the driver's queue actor. `ray.util.queue.Queue.put` waits in `ray.get`,
    and a task blocked in `ray.get` lends its CPU back to Ray's scheduler, which then starts another child
    on it: measured here, ~2.9 children ran at once on 2 CPUs, each slower (1,792 s of child time in a
    626 s sweep vs 1,213 s in the local pool's 630 s)."""

    def __init__(self, actor: Any):
        self.actor = actor

    def put(self, event: Event) -> None:
        self.actor.put_nowait.remote(event)


def _ray_child(payload: dict[str, Any], actor: Any) -> list[ChildResult]:
    """A Ray task: one child run, with at most as many torch threads as CPUs reserved for it."""
    return run_child(payload, _RayEvents(actor))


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
        local_store = tracking_uri if tracking_uri is not None and not is_remote(tracking_uri) else None
        if self.address and self.address not in ("local", "auto"):
            hostport = self.address.removeprefix("ray://")
            host, _, port = hostport.rpartition(":")
            if local_store is not None and (self.address.startswith("ray://") or not _is_this_machine(host)):
                raise ConfigError(self._local_store_message(local_store))
            try:
                socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT_S).close()
            except (OSError, ValueError) as exc:
                raise ConfigError(
                    f"--ray-address {self.address}: no Ray cluster answers there ({exc}); expected HOST:PORT of "
                    "a head node started with `ray start --head`"
                ) from None
        start = time.perf_counter()
        options: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}
        try:
            if self.address:
                with _native_stderr_dropped_on(ray.exceptions.AuthenticationError):
                    ray.init(address=self.address, **options)
            else:  # "local": a new runtime even where `ray start` left a cluster running on this machine;
                # Ray makes and uses its own token (~/.ray/auth_token) if this machine has none
                ray.init(address="local", num_cpus=usable_cores(), include_dashboard=False, **options)
        except ray.exceptions.AuthenticationError as exc:  # token authentication (Ray >= 2.52)
            reason = str(exc).split(". To connect")[0].strip()
            where = f"--ray-address {self.address}" if self.address else "the local Ray runtime"
            raise ConfigError(f"{where}: Ray token authentication failed ({reason}); {RAY_TOKEN_HINT}") from None
        self.startup_seconds = time.perf_counter() - start
        self.ray = ray
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        self.nodes = len(nodes)
        if local_store is not None and len({n["NodeManagerAddress"] for n in nodes}) > 1:
            self.close()
            raise ConfigError(self._local_store_message(local_store))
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
        pending = {task.remote({**p, "cpus": self.cpus_per_child}, events.actor): p for p in payloads}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0.2)
                _drain_ray(events, on_event)
                for ref in done:
                    payload = pending.pop(ref)
                    try:
                        results = ray.get(ref)
                    except ray.exceptions.RayError as exc:  # the worker died (killed, node lost, out of memory)
                        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                        error = f"{type(exc).__name__}: {first}"
                        results = [ChildResult(n, g, "FAILED", error=error) for n, g in payload_names(payload)]
                    yield from results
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
    states = child_states(tracker, env)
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
                },
            )
        )
    common = {"parent_run_id": parent.run_id, "tracking_uri": tracker.uri, "command": command}
    payloads = [{**common, "members": pack} for pack in pack_populations(members, population, backend.workers)]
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
    """Children that can train as one population (the same `trainer.population_key`) in packs of at most
    `cap`, at least one pack per worker when there are enough of them (one population process per usable
    core), dealt round-robin so each pack mixes the grids (OP-RL members spread their WeightUpdates).
    Children without a key (A2C) and everything when `cap` is 1 run alone."""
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
        packs.extend(group[i::n] for i in range(n))
    return packs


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
