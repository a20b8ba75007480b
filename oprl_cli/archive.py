"""A compact, committable export of the runs a table set reads, and a read-only store over it.

`oprl export` writes, for every FINISHED child run of one env and budget and for their sweep runs: the
run's name, status, start time, tags, params and final metrics, the small artifacts the tables open
(`ARTIFACTS`; the policy only up to `MAX_POLICY_BYTES`), and every metric history but the speed and loss
diagnostics (`HISTORIES_LEFT_OUT`: their final values only), downsampled to about `MAX_POINTS` points
(always keeping the last `KEEP_LAST` points, the minimum and the maximum, so what the tables compute
from a history — its last episodes, its best value — is exact); for each history it downsamples, the
count and sum of its points in `WINDOWS` equal windows of the run's env steps, so a window mean over
any divisor of them (eighths, fortieths) is exact too (older archives lack them: `metric_windows` is
None). One gzip'd JSON file, written
deterministically (sorted, no timestamp in the gzip header), a few MB for a paper sweep.

`Archive` (over one archive, or several of one env and budget) answers the read calls of `tracking.Tracker` that `oprl_cli.tables` makes (search_runs,
download_text, download_torch, metric_keys, metric_history), so `oprl table --archive FILE` rebuilds the
committed tables from the repository alone, with no tracking store.
"""

from __future__ import annotations

import base64
import datetime as dt
import gzip
import io
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from oprl_cli.config import ConfigError
from oprl_cli.runner import experiment_name
from oprl_cli.tracking import Tracker, window_stats

FORMAT = 1
MAX_POLICY_BYTES = 256_000
ARTIFACTS: dict[str, int | None] = {"config.toml": None, "eval_trace.csv": None, "policy.pt": MAX_POLICY_BYTES}
"""What the tables open, each with its size cap: the run's config and greedy trace always, whatever their
size (a Doom trace of 5 x 1,000 greedy steps is ~360 kB of CSV, ~10x smaller gzip'd); its policy
(delivery's policy maps) up to MAX_POLICY_BYTES: a larger one (Doom's CNN) is left out, no table opens it."""
MAX_POINTS, KEEP_LAST = 200, 20
WINDOWS = 80
"""Windows of a downsampled history's exact window statistics (`window_stats`): 80 = 8 x 10 = 40 x 2."""
HISTORIES_LEFT_OUT = ("perf/", "train/")
"""Histories no table or figure reads (the trainer's time shares and env steps/s, DQN's loss and Q values):
their final values stay in `metrics`, their histories in the store. About half of an archive's histories:
the 150-child paper sweep's archive 9.3 -> 5.2 MB."""


def downsample(points: list[tuple[int, float]]) -> list[tuple[int, float]]:
    """At most ~MAX_POINTS evenly spaced points, plus the last KEEP_LAST, the minimum and the maximum."""
    n = len(points)
    if n <= MAX_POINTS + KEEP_LAST:
        return points
    values = [v for _, v in points]
    keep = {round(i * (n - KEEP_LAST - 1) / (MAX_POINTS - 1)) for i in range(MAX_POINTS)}
    keep |= set(range(n - KEEP_LAST, n)) | {values.index(min(values)), values.index(max(values))}
    return [points[i] for i in sorted(keep)]


def _record(tracker: Tracker, run: Any) -> dict[str, Any]:
    rid = run.info.run_id
    artifacts = {}
    listed = {a.path: a.file_size for a in tracker.client.list_artifacts(rid)}
    for name, cap in ARTIFACTS.items():
        if name in listed and (cap is None or (listed[name] or 0) <= cap):
            artifacts[name] = base64.b64encode(tracker.download_bytes(rid, name)).decode()
    histories, windows = {}, {}
    total = int(run.data.params.get("total_steps", 0))
    for key in sorted(run.data.metrics):
        if key.startswith(HISTORIES_LEFT_OUT):
            continue
        points = tracker.metric_history(rid, key)
        histories[key] = downsample(points)
        if len(histories[key]) < len(points) and total > 0:
            counts, sums = window_stats(points, total, WINDOWS)
            windows[key] = {"total": total, "counts": [int(c) for c in counts], "sums": [float(s) for s in sums]}
    return {
        "run_id": rid,
        "experiment_id": run.info.experiment_id,
        "run_name": run.info.run_name,
        "status": run.info.status,
        "start_time": run.info.start_time,
        "tags": dict(sorted(run.data.tags.items())),
        "params": dict(sorted(run.data.params.items())),
        "metrics": dict(sorted(run.data.metrics.items())),
        "histories": histories,
        "windows": windows,
        "artifacts": artifacts,
    }


def export(tracker: Tracker, env: str, budget: str, path: Path) -> int:
    """Write the archive of `env`'s FINISHED child runs of `budget` and its sweep runs; returns the run count."""
    runs = [
        r
        for r in tracker.search_runs(experiment_name(env))
        if r.data.tags.get("budget") == budget
        and (r.data.tags.get("sweep") or ("config_hash" in r.data.tags and r.info.status == "FINISHED"))
    ]
    if not any("config_hash" in r.data.tags for r in runs):
        raise ConfigError(f"no FINISHED run of {env} at budget {budget!r} in tracking store {tracker.uri}")
    body = {
        "format": FORMAT,
        "env": env,
        "budget": budget,
        "exported from": tracker.uri,
        "exported": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "runs": sorted((_record(tracker, r) for r in runs), key=lambda r: (r["start_time"], r["run_id"])),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, filename="") as f:
        f.write(json.dumps(body, sort_keys=True, separators=(",", ":")).encode())
    tmp.replace(path)  # never a half-written archive under the final name
    return len(runs)


class LiveExport:
    """The archive at `path` of a store's FINISHED runs of `env` and `budget`, kept current while a sweep
    runs (`oprl compare --export`). A child's end marks it stale; the next event of the sweep (another
    child's start or progress) or `flush` rewrites it, so the members of a population, which end
    together, cost one export, not one each. `report` gets one line per export, `warn` one per failed
    export: a failure does not stop the sweep, whose runs are safe in the store."""

    def __init__(
        self,
        tracker: Tracker,
        env: str,
        budget: str,
        path: Path,
        report: Callable[[str], None],
        warn: Callable[[str], None],
    ):
        self.tracker, self.env, self.budget, self.path = tracker, env, budget, path
        self.report, self.warn = report, warn
        self.stale = False

    def on_event(self, event: dict[str, Any]) -> None:
        if event["kind"] == "end":
            self.stale = self.stale or event.get("status") == "FINISHED"
        elif self.stale:
            self.flush()

    def flush(self) -> None:
        """Rewrite the archive now (atomically, `export`)."""
        from oprl_cli.tracking import TRACKING_ERRORS

        self.stale = False
        try:
            count = export(self.tracker, self.env, self.budget, self.path)
        except (ConfigError, OSError, *TRACKING_ERRORS) as exc:
            self.warn(f"--export {self.path}: not written ({exc}); `oprl export` it later")
        else:
            self.report(f"exported {count} runs of {self.env} ({self.budget} budget) to {self.path}")


class Archive:
    """A read-only store over one exported archive, or several of one env and budget read as one (runs
    made in two stores, e.g. on two machines: `oprl table --archive A --archive B`), with the reads the
    table builders make. A folder stands for every `*.json.gz` archive directly in it (`--archive
    results/doom`: a sweep exported store by store, one archive each, read without naming each one)."""

    def __init__(self, paths: Path | Sequence[Path]):
        given = [paths] if isinstance(paths, Path) else list(paths)
        self.paths = [file for path in given for file in archive_files(path)]
        bodies = [_read(path) for path in self.paths]
        kinds = {(body["env"], body["budget"]) for body in bodies}
        if len(kinds) > 1:
            found = ", ".join(
                f"{path} ({body['env']}, {body['budget']})" for path, body in zip(self.paths, bodies, strict=True)
            )
            raise ConfigError(f"--archive: archives of one env and budget only, got {found}")
        self.env, self.budget = kinds.pop()
        self.path = self.paths[0]
        self.uri = "archive:" + ", ".join(map(str, given))  # tables/report.py's Regenerate line splits it
        self.files = ", ".join(map(str, self.paths)) if given != self.paths else None
        """The files a folder held (None: the archives were named): the provenance lists them."""
        self.sources = [(body["exported from"], body["exported"]) for body in bodies]
        """(the store it was exported from, when) of each archive: the provenance of its tables."""
        if len(bodies) == 1:  # one store behind it: the tables' MLflow links point there
            self.exported_from = bodies[0]["exported from"]
        self.records: dict[str, dict[str, Any]] = {}
        for body in bodies:
            for record in body["runs"]:
                self.records.setdefault(record["run_id"], record)  # a run in two archives: the same export

    def find_experiment(self, name: str) -> str | None:
        """The experiment id the runs had in the store they were exported from (None: several stores)."""
        ids = {r["experiment_id"] for r in self.records.values()}
        one_store = len(self.sources) == 1
        return ids.pop() if one_store and name == experiment_name(self.env) and len(ids) == 1 else None

    def search_runs(self, experiment: str, filter_string: str = "") -> list[Any]:
        if filter_string:
            raise ValueError("an archive answers no filters")
        if experiment != experiment_name(self.env):
            return []
        return [
            SimpleNamespace(
                info=SimpleNamespace(
                    run_id=r["run_id"], run_name=r["run_name"], status=r["status"], start_time=r["start_time"]
                ),
                data=SimpleNamespace(tags=r["tags"], params=r["params"], metrics=r["metrics"]),
            )
            for r in self.records.values()
        ]

    def _artifact(self, run_id: str, name: str) -> bytes:
        record = self.records[run_id]
        if name not in record["artifacts"]:
            raise ConfigError(f"{self.uri}: run {record['run_name']} has no exported artifact {name!r}")
        return base64.b64decode(record["artifacts"][name])

    def download_text(self, run_id: str, path: str) -> str:
        return self._artifact(run_id, path).decode()

    def download_torch(self, run_id: str, path: str) -> Any:
        return torch.load(io.BytesIO(self._artifact(run_id, path)), weights_only=True)

    def metric_keys(self, run_id: str) -> list[str]:
        return sorted(self.records[run_id]["metrics"])

    def metric_history(self, run_id: str, key: str) -> list[tuple[int, float]]:
        return [(int(s), float(v)) for s, v in self.records[run_id]["histories"].get(key, [])]

    def metric_windows(self, run_id: str, key: str, total: int, n: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Exact: from the exported window statistics (`n` dividing `WINDOWS`), or from a history that was
        exported whole (shorter than a downsampled one can be); None for a downsampled history without them
        (an archive from before they were exported, or windows that do not divide `WINDOWS`)."""
        record = self.records[run_id]
        stored = record.get("windows", {}).get(key)
        if stored is not None and stored["total"] == total and WINDOWS % n == 0:
            counts, sums = np.array(stored["counts"], np.float64), np.array(stored["sums"], np.float64)
            return counts.reshape(n, -1).sum(axis=1), sums.reshape(n, -1).sum(axis=1)
        history = self.metric_history(run_id, key)
        if stored is None and len(history) < MAX_POINTS + KEEP_LAST:
            return window_stats(history, total, n)
        return None


def archive_files(path: Path) -> list[Path]:
    """The archive `path`, or the archives in the folder `path` (by name); a ConfigError for an empty folder."""
    if not path.is_dir():
        return [path]
    files = sorted(path.glob("*.json.gz"), key=lambda p: p.name.removesuffix(".json.gz"))
    if not files:
        raise ConfigError(f"--archive {path}: a folder with no *.json.gz archive in it; give an `oprl export` file")
    return files


def _read(path: Path) -> dict[str, Any]:
    """One archive's body, or a ConfigError naming the file and what is wrong with it."""
    try:
        with gzip.open(path, "rt") as f:
            body = json.load(f)
    except FileNotFoundError:
        raise ConfigError(f"--archive {path}: no such file") from None
    except (OSError, EOFError, ValueError) as exc:
        raise ConfigError(f"--archive {path}: not a readable oprl archive ({type(exc).__name__})") from None
    if not isinstance(body, dict) or body.get("format") != FORMAT:
        raise ConfigError(f"--archive {path}: not an oprl archive of format {FORMAT}")
    return body
