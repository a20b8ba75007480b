"""The local backend: children in spawned worker processes on this machine, one pipe each."""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection as mp_connection
import os
import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from oprl_cli.backends.child import ChildResult, Event, payload_names, run_child, usable_cores, worker_code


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
    worker_code()  # this worker's code, all of it loaded now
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
    """Children on this machine in at most `workers` spawned worker processes, each with a pipe of its
    own: a worker that dies (kill -9, out of memory) fails only the child it was running, a new worker
    takes its place, and the other children go on.

    Placed by cost (issue 36): a child starts only while the cores the running ones keep busy (each
    payload's `cores`: its torch threads or its env workers, whichever are more) leave room for its own,
    or when nothing runs (a child bigger than the machine runs alone). A child keeps its configured torch
    threads wherever it runs, so its numbers do not depend on the sweep: a Doom child (2 env workers, 2
    threads) on 2 cores runs alone, 1-core delivery children side by side.

    Interrupted (Ctrl-C, or SIGTERM to the driver), it starts no more children, asks the running ones to
    stop (SIGTERM: each saves a checkpoint and ends its run KILLED), waits for them, then re-raises."""

    STOP_GRACE_S = 120.0
    """How long stopping children get to checkpoint before they are killed."""

    def __init__(self, workers: int | None = None):
        self.cores = usable_cores()
        self.workers = workers or self.cores
        self.info = {"backend": "local"}

    def close(self) -> None:
        pass

    def run(self, payloads: list[dict[str, Any]], on_event: Callable[[Event], None]) -> Iterator[ChildResult]:
        ctx = mp.get_context("spawn")
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        # a child that owns the machine's cores pins its env workers (others would stack on the first cores)
        queue = [{**p, "pin": self.workers == 1 or p.get("cores", 1) >= self.cores} for p in payloads]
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

    def _fits(self, slots: list[_Slot], payload: dict[str, Any]) -> bool:
        """Whether `payload` may start now: nothing runs, or the cores left hold its own."""
        busy = sum(s.payload.get("cores", 1) for s in slots if s.payload is not None)
        return busy == 0 or busy + payload.get("cores", 1) <= self.cores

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
                    if slot.payload is None and queue and not interrupted and self._fits(slots, queue[0]):
                        if not self._assign(slot, queue):
                            slots.remove(slot)  # an idle worker that died: its payload went back to the queue
                while queue and not interrupted and len(slots) < self.workers and self._fits(slots, queue[0]):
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
