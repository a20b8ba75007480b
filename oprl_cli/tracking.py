"""MLflow tracking: the only module of oprl that imports mlflow.

Default store: SQLite at `<cwd>/mlruns/mlflow.db` with artifacts under `<cwd>/mlruns/artifacts`,
both ABSOLUTE (relative URIs break in workers that change directory). `--tracking-uri` or
`MLFLOW_TRACKING_URI` overrides. Metrics are buffered and sent with `log_batch` (one `log_metric`
call per point costs ~5.6 ms here; batches are ~60x cheaper).
"""

from __future__ import annotations

import base64
import fcntl
import io
import json
import logging
import math
import os
import subprocess
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import quote, urlparse

import numpy as np
import torch

from oprl_cli import __version__
from oprl_cli.config import ConfigError

os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2")
os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")
os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")  # its "View run at" lines

from mlflow.entities import Metric, Param, RunTag  # noqa: E402
from mlflow.exceptions import MlflowException  # noqa: E402
from mlflow.tracking import MlflowClient  # noqa: E402
from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME  # noqa: E402

logging.getLogger("mlflow").setLevel(logging.WARNING)
logging.getLogger("alembic").setLevel(logging.WARNING)

PARENT_TAG = MLFLOW_PARENT_RUN_ID
PROCESS_DIED = "oprl.process_died"
"""Tag of a run ended by someone else because its process was gone: a sweep rerun resumes it."""

EXPERIMENT_KIND = {"mlflow.experimentKind": "custom_model_development"}
"""MLflow 3's UI opens an experiment with this tag in its model-training view, not its GenAI one."""
NOTE = "mlflow.note.content"
"""The experiment's description in MLflow's UI."""

TRACKING_ERRORS = (MlflowException,)
"""What a failing store or server raises (the CLI turns these into one line)."""

_MAX_METRICS_PER_BATCH = 1000
_MAX_PARAMS_PER_BATCH = 100


def default_tracking_uri() -> str:
    """`MLFLOW_TRACKING_URI` if set, else the local SQLite store under `./mlruns/` (absolute)."""
    if uri := os.environ.get("MLFLOW_TRACKING_URI"):
        return uri
    return f"sqlite:///{(Path.cwd() / 'mlruns' / 'mlflow.db').resolve()}"


def _local_store_dir(uri: str) -> Path | None:
    if uri.startswith("sqlite:///"):
        return Path(uri.removeprefix("sqlite:///")).parent
    return None


def is_remote(uri: str) -> bool:
    """True for a tracking server (http/https/databricks); False for a store on this machine's disk
    (sqlite:, file:, or a plain path), which workers on other machines cannot write."""
    return urlparse(uri).scheme in ("http", "https", "databricks")


HEALTH_TIMEOUT_S = 5.0


def check_server(uri: str, timeout: float = HEALTH_TIMEOUT_S) -> None:
    """Fail fast (ConfigError within `timeout` seconds) when an http(s) tracking server does not answer
    its `/health` endpoint; MLflow's own client would retry with backoff for much longer."""
    url = uri.rstrip("/") + "/health"
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp:
            body = resp.read(64).decode(errors="replace").strip()
    except urllib.error.HTTPError as exc:
        raise ConfigError(
            f"tracking server {uri}: GET /health answered HTTP {exc.code}; is it an MLflow tracking server?"
        ) from None
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise ConfigError(f"tracking server {uri} is unreachable ({reason}); start it or fix --tracking-uri") from None
    if body != "OK":
        raise ConfigError(f"tracking server {uri}: GET /health answered {body!r}, not an MLflow server's 'OK'")
    # /health is open on an `mlflow server --app-name basic-auth`; the API is not: one request with the
    # credentials MLflow's client will send tells a refusal apart before anything is written
    probe = urllib.request.Request(uri.rstrip("/") + "/api/2.0/mlflow/experiments/search?max_results=1")
    user, password = os.environ.get("MLFLOW_TRACKING_USERNAME"), os.environ.get("MLFLOW_TRACKING_PASSWORD")
    if user and password:
        probe.add_header("Authorization", "Basic " + base64.b64encode(f"{user}:{password}".encode()).decode())
    elif token := os.environ.get("MLFLOW_TRACKING_TOKEN"):
        probe.add_header("Authorization", f"Bearer {token}")
    try:
        urllib.request.urlopen(probe, timeout=timeout).close()
    except urllib.error.HTTPError as exc:
        if exc.code in (401, 403):
            raise ConfigError(
                f"tracking server {uri} refused oprl's credentials (HTTP {exc.code}); set MLFLOW_TRACKING_USERNAME "
                "and MLFLOW_TRACKING_PASSWORD to a user of the server (mlflow server --app-name basic-auth)"
            ) from None
    except (urllib.error.URLError, OSError):
        pass  # anything else is MLflow's client's to report


def ui_command(uri: str) -> str:
    """The exact command that browses this store (`mlflow ui` ignores MLFLOW_TRACKING_URI)."""
    return f"mlflow ui --backend-store-uri {uri}" if _local_store_dir(uri) else f"open {uri} in a browser"


UI_ADDRESS = "http://127.0.0.1:5000"
"""Where `mlflow ui` serves by default."""
VIEW_KEY = "oprl"
"""The runs view oprl stores on each experiment (MLflow's shared view state, experiment tag
`mlflow.sharedViewState.<key>`): the link opens it with the greedy evaluation as columns."""


def runs_view(uri: str, experiment_id: str, shared: bool = True) -> str:
    """The link that opens the runs table of one experiment in MLflow's model-training view (with
    `shared`, in the view `Tracker.share_view` stored: only where the experiment has it)."""
    base = UI_ADDRESS if _local_store_dir(uri) else uri.rstrip("/")
    view = f"&viewStateShareKey={VIEW_KEY}" if shared else ""
    return f"{base}/#/experiments/{experiment_id}/runs?workflowType=machine_learning{view}"


def compare_view(uri: str, experiment_id: str, run_ids: list[str]) -> str:
    """The link to MLflow's side-by-side comparison of `run_ids` (its compare-runs page)."""
    base = UI_ADDRESS if _local_store_dir(uri) else uri.rstrip("/")
    runs = quote(json.dumps(run_ids, separators=(",", ":")))
    return f"{base}/#/compare-runs?runs={runs}&experiments={quote(json.dumps([experiment_id]))}"


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class RunSource(Protocol):
    """The reads the table builders make: a `Tracker`, or an exported archive (`archive.Archive`)."""

    uri: str

    def find_experiment(self, name: str) -> str | None: ...

    def search_runs(self, experiment: str, filter_string: str = "") -> list[Any]: ...

    def download_text(self, run_id: str, path: str) -> str: ...

    def download_torch(self, run_id: str, path: str) -> Any: ...

    def metric_keys(self, run_id: str) -> list[str]: ...

    def metric_history(self, run_id: str, key: str) -> list[tuple[int, float]]: ...

    def metric_windows(self, run_id: str, key: str, total: int, n: int) -> tuple[np.ndarray, np.ndarray] | None:
        """`window_stats` of the metric's whole history, or None where only a sample of it is kept."""
        ...


def window_stats(points: list[tuple[int, float]], total: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The count and the sum of the points in each of `n` equal windows of env steps, window i holding the
    steps s with i = floor(s n / total) (the last window also holds `total` and anything past it). Integer
    arithmetic: windows of n merge exactly into those of any divisor of n."""
    steps = np.array([step for step, _ in points], dtype=np.int64)
    values = np.array([value for _, value in points], dtype=np.float64)
    idx = np.minimum(steps * n // max(total, 1), n - 1)
    return np.bincount(idx, minlength=n).astype(np.float64), np.bincount(idx, values, minlength=n)


class Tracker:
    """A client bound to one tracking URI."""

    def __init__(self, uri: str | None = None):
        self.uri = uri or default_tracking_uri()
        store = _local_store_dir(self.uri)
        if store is not None:
            try:
                store.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ConfigError(f"tracking store {store}: cannot create it ({exc.strerror})") from None
        if store is None:
            if urlparse(self.uri).scheme in ("http", "https"):
                check_server(self.uri)
            self.client = MlflowClient(tracking_uri=self.uri)
            return
        # Two processes creating a fresh SQLite store at once race on the schema migration:
        # serialise the first touch of the store across processes.
        with open(store / ".init.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            self.client = MlflowClient(tracking_uri=self.uri)
            self.client.search_experiments(max_results=1)

    def experiment_id(self, name: str, note: str | None = None) -> str:
        """Get or create the experiment (one per env), tagged as model training and described by `note`
        (an experiment made before these tags gets them now)."""
        tags = {**EXPERIMENT_KIND, **({NOTE: note} if note else {})}
        exp = self.client.get_experiment_by_name(name)
        if exp is None:
            store = _local_store_dir(self.uri)
            location = (store / "artifacts" / name).as_uri() if store else None
            try:
                return self.client.create_experiment(name, artifact_location=location, tags=tags)
            except MlflowException:  # created concurrently by another process
                exp = self.client.get_experiment_by_name(name)
                assert exp is not None  # (it exists now)
        for key, value in tags.items():
            if exp.tags.get(key) != value:
                self.client.set_experiment_tag(exp.experiment_id, key, value)
        return exp.experiment_id

    def share_view(self, experiment: str, objectives: list[str], expanded: list[str]) -> None:
        """Store the runs view the printed link opens: run name, the greedy evaluation of each objective,
        scheme, setting, seed, gamma as columns, ranked by the main objective's (MLflow then lists the
        children of a sweep beside it rather than folded under it), the runs in `expanded` unfolded."""
        experiment_id = self.experiment_id(experiment)
        columns = ["attributes.`Run Name`", *(f"metrics.`eval/{o}`" for o in objectives)]
        columns += ["tags.`scheme`", "tags.`setting`", "tags.`seed`", "params.`gamma`", "tags.`budget`"]
        state = {
            "selectedColumns": columns,
            "runsExpanded": {run_id: True for run_id in expanded},
            "orderByKey": f"metrics.`eval/{objectives[0]}`",
            "orderByAsc": False,
            "lifecycleFilter": "Active",
            "startTime": "ALL",
        }
        self.client.set_experiment_tag(experiment_id, f"mlflow.sharedViewState.{VIEW_KEY}", json.dumps(state))

    def has_view(self, experiment_id: str) -> bool:
        return f"mlflow.sharedViewState.{VIEW_KEY}" in self.client.get_experiment(experiment_id).tags

    def find_experiment(self, name: str) -> str | None:
        """The id of an existing experiment, or None (creates nothing)."""
        exp = self.client.get_experiment_by_name(name)
        return exp.experiment_id if exp is not None else None

    def start_run(
        self,
        experiment: str,
        run_name: str,
        tags: dict[str, str],
        params: dict[str, Any],
        parent_run_id: str | None = None,
        flush_every: float | None = 5.0,
        note: str | None = None,
    ) -> RunHandle:
        all_tags = {MLFLOW_RUN_NAME: run_name, "git_commit": git_commit(), "oprl_version": __version__, **tags}
        if parent_run_id:
            all_tags[MLFLOW_PARENT_RUN_ID] = parent_run_id
        run = self.client.create_run(self.experiment_id(experiment, note), tags=all_tags, run_name=run_name)
        handle = RunHandle(self.client, run.info.run_id, flush_every)
        items = [Param(k, str(v)[:6000]) for k, v in params.items()]
        for i in range(0, len(items), _MAX_PARAMS_PER_BATCH):
            self.client.log_batch(handle.run_id, params=items[i : i + _MAX_PARAMS_PER_BATCH])
        return handle

    def search_runs(self, experiment: str, filter_string: str = "") -> list[Any]:
        """Every run of an experiment matching an MLflow filter (none if the experiment does not exist)."""
        exp = self.client.get_experiment_by_name(experiment)
        if exp is None:
            return []
        out: list[Any] = []
        token: str | None = None
        while True:  # servers cap a page (1,000 runs on a tracking server), so follow the page tokens
            page = self.client.search_runs([exp.experiment_id], filter_string, max_results=1000, page_token=token)
            out.extend(page)
            token = page.token
            if not token:
                return out

    def close_orphans(self, experiment: str, parent_run_id: str, reason: str) -> list[str]:
        """End as FAILED every child of `parent_run_id` still RUNNING (its process is gone); their ids."""
        orphans = self.search_runs(experiment, f"tags.`{MLFLOW_PARENT_RUN_ID}` = '{parent_run_id}'")
        ids = []
        for run in orphans:
            if run.info.status == "RUNNING":
                self.end_run(run.info.run_id, "FAILED", {"error": reason, PROCESS_DIED: "true"})
                ids.append(run.info.run_id)
        return ids

    def checkpoint_dir(self, run_id: str) -> Path:
        """Where a run of this store keeps its checkpoints: beside a local store, else OPRL_CHECKPOINTS."""
        from oprl_cli.checkpoint import default_root

        store = _local_store_dir(self.uri)
        return (store / "checkpoints" if store else default_root()) / run_id

    def reopen_run(self, run_id: str) -> RunHandle:
        """Mark an existing run RUNNING again (a resume) and return a training handle for it."""
        self.client.update_run(run_id, status="RUNNING")
        return RunHandle(self.client, run_id, flush_every=None)

    def end_run(self, run_id: str, status: str, tags: dict[str, str]) -> None:
        """End another process's run (e.g. one whose process died) with a status and tags."""
        self.client.log_batch(run_id, tags=[RunTag(k, str(v)[:5000]) for k, v in tags.items()])
        self.client.set_terminated(run_id, status=status)

    def open_run(self, run_id: str) -> tuple[RunHandle, Any]:
        """Reopen an existing run (e.g. for `oprl eval`); unknown ids raise ConfigError."""
        try:
            run = self.client.get_run(run_id)
        except MlflowException:
            raise ConfigError(f"unknown run id {run_id!r} in tracking store {self.uri}") from None
        return RunHandle(self.client, run_id), run

    def download_text(self, run_id: str, path: str) -> str:
        return self.download_bytes(run_id, path).decode()

    def download_bytes(self, run_id: str, path: str) -> bytes:
        with tempfile.TemporaryDirectory() as tmp:
            return Path(self.client.download_artifacts(run_id, path, tmp)).read_bytes()

    def metric_keys(self, run_id: str) -> list[str]:
        """The keys of every metric the run logged."""
        return sorted(self.client.get_run(run_id).data.metrics)

    def metric_history(self, run_id: str, key: str) -> list[tuple[int, float]]:
        """(step, value) of every point of a metric."""
        return [(m.step, m.value) for m in self.client.get_metric_history(run_id, key)]

    def metric_windows(self, run_id: str, key: str, total: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        return window_stats(self.metric_history(run_id, key), total, n)

    def download_torch(self, run_id: str, path: str) -> Any:
        with tempfile.TemporaryDirectory() as tmp:
            return torch.load(self.client.download_artifacts(run_id, path, tmp), weights_only=True)


class RunHandle:
    """Buffered metric logging and artifacts for one run.

    With `flush_every=None` (training runs) metrics are sent only by explicit `flush()` calls, which the
    runner makes right after each checkpoint, and at the end: the store then never holds points past the
    latest checkpoint, so a resumed run does not log any step twice."""

    def __init__(self, client: MlflowClient, run_id: str, flush_every: float | None = 5.0):
        self.client, self.run_id, self.flush_every = client, run_id, flush_every
        self._pending: list[Metric] = []
        self._last_flush = time.monotonic()
        self.skip_through = -1
        """Drop points at steps <= this: they are in the store already (a resume from an older checkpoint
        than the newest flushed one, e.g. after a corrupt newest checkpoint)."""

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        if step <= self.skip_through:
            return
        ts = int(time.time() * 1000)
        self._pending.extend(Metric(k, float(v), ts, int(step)) for k, v in metrics.items() if not math.isnan(v))
        if self.flush_every is not None and (
            len(self._pending) >= _MAX_METRICS_PER_BATCH or time.monotonic() - self._last_flush > self.flush_every
        ):
            self.flush()

    def pending(self) -> list[tuple[str, float, int, int]]:
        """The metric points not yet sent: (key, value, timestamp ms, step)."""
        return [(m.key, m.value, m.timestamp, m.step) for m in self._pending]

    def drop_pending(self) -> None:
        self._pending.clear()

    def relog(self, points: list[tuple[str, float, int, int]]) -> None:
        """Send points saved in a checkpoint (with their original timestamps)."""
        self._pending.extend(Metric(k, v, ts, step) for k, v, ts, step in points)
        self.flush()

    def flush(self) -> None:
        for i in range(0, len(self._pending), _MAX_METRICS_PER_BATCH):
            self.client.log_batch(self.run_id, metrics=self._pending[i : i + _MAX_METRICS_PER_BATCH])
        self._pending.clear()
        self._last_flush = time.monotonic()

    def set_tags(self, tags: dict[str, str]) -> None:
        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)[:5000]) for k, v in tags.items()])

    def log_text(self, text: str, artifact_path: str) -> None:
        self.client.log_text(self.run_id, text, artifact_path)

    def log_torch(self, state: Any, artifact_path: str) -> None:
        buf = io.BytesIO()
        torch.save(state, buf)
        self.log_bytes(buf.getvalue(), artifact_path)

    def log_bytes(self, data: bytes, artifact_path: str) -> None:
        """Store `data` as the artifact file `artifact_path` (e.g. a recorded episode's GIF)."""
        with tempfile.TemporaryDirectory() as tmp:
            local = Path(tmp) / Path(artifact_path).name
            local.write_bytes(data)
            parent = str(Path(artifact_path).parent)
            self.client.log_artifact(self.run_id, str(local), None if parent == "." else parent)

    def finish(self, status: str) -> None:
        """Flush and end the run with MLflow status FINISHED, FAILED or KILLED."""
        self.flush()
        self.client.set_terminated(self.run_id, status=status)
