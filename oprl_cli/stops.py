"""How the training loop stops early: SIGINT/SIGTERM requests it checks once per iteration
(`Interrupted` after a checkpoint), `Diverged` when a loss becomes non-finite, and `EnvWorkerDied` when a
process stepping a member's envs is gone."""

from __future__ import annotations

import math
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM: the loop stopped at a consistent point after saving a checkpoint."""

    def __init__(self, signame: str, env_steps: int, saved: bool):
        super().__init__(f"{signame} at env step {env_steps}")
        self.signame, self.env_steps, self.saved = signame, env_steps, saved
        self.run_id: str | None = None  # filled in by the runner


class EnvWorkerDied(RuntimeError):
    """An env worker process died, or its envs failed (a ViZDoom engine killed, say): the member's run ends
    FAILED, tagged as a process death, so `--resume` and a sweep rerun continue it from its last checkpoint."""

    def __init__(self, message: str):
        super().__init__(message)
        self.run_id: str | None = None  # filled in by the runner


class Diverged(RuntimeError):
    """A loss, a metric or a parameter became NaN or Inf: the run is aborted (its last good checkpoint kept)."""


@contextmanager
def stop_requests() -> Iterator[dict[str, str]]:
    """SIGINT / SIGTERM set a flag the loop checks once per iteration (so it stops where its state is
    consistent); a second SIGINT (Ctrl-C twice) interrupts at once, a repeated SIGTERM (a sweep driver
    forwarding the stop) is ignored. Only in the main thread (elsewhere: no handlers)."""
    flag: dict[str, str] = {}
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        if flag:
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            return
        flag["signal"] = signal.Signals(signum).name

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def check_finite(values: dict[str, float], env_steps: int) -> None:
    """Losses must stay finite (other metrics may be NaN by definition, e.g. an explained variance of
    constant returns)."""
    bad = {k: v for k, v in values.items() if "loss" in k and not math.isfinite(v)}
    if bad:
        named = ", ".join(f"{k} = {v}" for k, v in bad.items())
        raise Diverged(f"non-finite {named} at env step {env_steps}")
