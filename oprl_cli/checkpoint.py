"""Checkpoint files: written atomically, read newest first with a fallback.

A checkpoint is one `torch.save` file `ckpt-<env steps>.pt` in the run's checkpoint folder
(`<store>/checkpoints/<run id>/` for a local store, `$OPRL_CHECKPOINTS/<run id>/` or
`~/.cache/oprl/checkpoints/<run id>/` for a tracking server; the folder is the run's `checkpoint_dir`
tag). Each is written to a temporary file, fsynced, then renamed over its final name, so a crash
mid-write never leaves a partial file under a checkpoint's name; the newest `keep` are kept. Reading
tries the newest first and falls back to older ones when a file is unreadable (truncated, corrupt).

These are our own trusted files (they hold numpy arrays, RNG states and pickled environments), so they
are loaded with `weights_only=False`; never point `--resume` at a checkpoint folder you did not write.
"""

from __future__ import annotations

import io
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from oprl_cli.config import ConfigError

FORMAT = 3
"""Bumped when the layout of a checkpoint changes; formats not in READS are refused with a message. The
layout each format stands for is pinned by tests/checkpoint_layout.json (tests/test_checkpoint.py): a
layout change without a bump fails the suite. 2: DQN's Adam state as one flat row per member (issue 17).
3: each member's training clock (`wall_seconds`, `timed_steps`), so a resumed run's perf/mean_sps covers
every segment."""
READS = (2, 3)
"""The formats this code restores: 2 differs from 3 only by the clock it lacks (its steps stay untimed)."""

_NAME = re.compile(r"^ckpt-(\d{12})\.pt$")


def default_root() -> Path:
    return Path(os.environ.get("OPRL_CHECKPOINTS", Path.home() / ".cache" / "oprl" / "checkpoints"))


def files(directory: Path) -> list[tuple[int, Path]]:
    """(env steps, path) of the checkpoints in `directory`, newest first."""
    if not directory.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in directory.iterdir() if (m := _NAME.match(p.name))]
    return sorted(found, reverse=True)


def save(directory: Path, env_steps: int, state: dict[str, Any], keep: int = 2) -> Path:
    """Write `state` as the checkpoint of `env_steps` (atomically), then drop all but the newest `keep`."""
    directory.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "env_steps": env_steps, **state}, buf)
    final = directory / f"ckpt-{env_steps:012d}.pt"
    fd, tmp = tempfile.mkstemp(prefix=".ckpt-", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(buf.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # the rename itself survives a power cut
    finally:
        os.close(dir_fd)
    for _, old in files(directory)[keep:]:
        old.unlink(missing_ok=True)
    return final


@dataclass
class Loaded:
    state: dict[str, Any]
    path: Path
    skipped: list[str] = field(default_factory=list)
    """'<file>: <why>' for each newer checkpoint that could not be read."""


def load_latest(directory: Path) -> Loaded | None:
    """The newest readable checkpoint (None when there is none at all); ConfigError if every one is unreadable."""
    candidates = files(directory)
    if not candidates:
        return None
    skipped = []
    for _, path in candidates:
        try:
            state = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as exc:  # truncated zip, bad pickle, wrong magic number, ...
            skipped.append(f"{path.name}: unreadable ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})")
            continue
        if not isinstance(state, dict) or state.get("format") not in READS:
            skipped.append(f"{path.name}: not an oprl checkpoint of format {' or '.join(map(str, READS))}")
            continue
        return Loaded(state, path, skipped)
    raise ConfigError(f"no readable checkpoint in {directory}: " + "; ".join(skipped))


def layout(value: Any) -> Any:
    """The structure of a checkpoint state, independent of its numbers: dict keys, list/tuple element
    structure (of the first element: episode lists vary in length), dtype and number of dimensions of
    each tensor or array, the type name of any other leaf."""
    if isinstance(value, dict):
        return {str(k): layout(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [type(value).__name__, layout(value[0]) if value else None]
    if isinstance(value, torch.Tensor | np.ndarray):
        return f"{type(value).__name__}:{value.dtype}:{value.ndim}d"
    return type(value).__name__


def remove(directory: Path) -> None:
    """Delete a run's checkpoints (and the folder, when nothing else is in it)."""
    for _, path in files(directory):
        path.unlink(missing_ok=True)
    for tmp in directory.glob(".ckpt-*.tmp") if directory.is_dir() else []:
        tmp.unlink(missing_ok=True)
    try:
        directory.rmdir()
    except OSError:
        pass


def _measure(env: str, budget: str, scheme: str, total_steps: int, every: int) -> None:
    """Train one run with a checkpoint every `every` env steps; print each checkpoint's size and write time."""
    import time

    from oprl_cli.experiments import resolve
    from oprl_cli.trainer import train

    class Timed:
        def due(self, env_steps: int) -> bool:
            return env_steps % every == 0

        def save(self, state: dict[str, Any], env_steps: int) -> None:
            start = time.perf_counter()
            path = save(directory, env_steps, state)
            ms = (time.perf_counter() - start) * 1000
            print(f"{env} {scheme} env step {env_steps}: {path.stat().st_size / 1e6:.1f} MB written in {ms:.0f} ms")

    cfg = resolve(env, budget, {"scheme.name": scheme, "total_steps": total_steps})
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp)
        start = time.perf_counter()
        result = train(cfg, checkpointer=Timed())
        wall = time.perf_counter() - start
    print(f"training {wall:.1f} s ({result.env_steps / wall:.0f} env steps/s)")


if __name__ == "__main__":
    # python -m oprl_cli.checkpoint ENV BUDGET SCHEME TOTAL_STEPS EVERY, e.g. doom quick oprl 64000 16000
    import sys

    env_, budget_, scheme_, total_, every_ = sys.argv[1:6]
    _measure(env_, budget_, scheme_, int(total_), int(every_))
