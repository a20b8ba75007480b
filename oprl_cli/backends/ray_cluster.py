"""The Ray backend: children as plain `ray.remote` tasks on a local Ray runtime or a cluster (not Ray Tune,
so the parent/child runs and the live display stay ours). Ray is an optional extra, imported when used."""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from typing import Any

from oprl_cli.backends.child import ChildResult, Event, payload_names, run_child, usable_cores
from oprl_cli.config import ConfigError
from oprl_cli.tracking import is_remote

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
    """A Ray task: one child run (its payload, with its configured torch threads)."""
    return run_child(payload, _RayEvents(actor))


class RayBackend:
    """Children as plain Ray tasks (one `ray.remote` call each), each reserving the cores it keeps busy
    (`RunConfig.cores`: a Doom child 2), at least `cpus_per_child` and at most one node's CPUs.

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
        # the most a child may reserve: one node's CPUs (a task asking for more would never be scheduled)
        self.node_cpus = max((n.get("Resources", {}).get("CPU", 0.0) for n in nodes), default=cpus) or cpus_per_child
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
            "start an MLflow server (see docs/cluster.md) and pass --tracking-uri http://HOST:5000"
        )

    def run(self, payloads: list[dict[str, Any]], on_event: Callable[[Event], None]) -> Iterator[ChildResult]:
        ray = self.ray
        from ray.util.queue import Queue

        events = Queue(actor_options={"num_cpus": 0})
        task = ray.remote(max_retries=0)(_ray_child)
        # each child reserves what it keeps busy (its torch threads or env workers), at least cpus_per_child
        pending = {
            task.options(num_cpus=min(max(self.cpus_per_child, p.get("cores", 1)), self.node_cpus)).remote(
                p, events.actor
            ): p
            for p in payloads
        }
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
