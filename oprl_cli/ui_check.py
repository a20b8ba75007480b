"""The check a person would do in a browser (issue 18): serve a store with `mlflow ui`, open the link oprl
prints in a real headless Chromium, and read what the page shows.

    python -m oprl_cli.ui_check [--store mlruns] [--env delivery] [--screenshot results/browser/runs-view.png]

(`make browser-check` runs it on the store `make run` made.) It passes when the rendered runs view holds
the newest sweep run and its children by name, with the greedy evaluation of the env's main objective
as a column; it prints what it found, writes the screenshot, and exits 1 otherwise. Needs Debian's
`chromium` (`apt-get install chromium`); tests/slow/test_ui_check.py skips, saying so, where it is missing.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

BROWSERS = ("chromium", "chromium-browser", "google-chrome")


def browser() -> str | None:
    """The first headless-capable browser on PATH, or None."""
    return next((path for name in BROWSERS if (path := shutil.which(name))), None)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(uri: str, port: int, timeout: float = 180.0) -> subprocess.Popen:
    """`mlflow ui` on `uri` at 127.0.0.1:`port`, once its /health answers (it is slow to start here)."""
    mlflow = Path(sys.executable).with_name("mlflow")
    proc = subprocess.Popen(
        [str(mlflow), "ui", "--backend-store-uri", uri, "--host", "127.0.0.1", "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        # no GenAI job runners (about ten extra processes of ~240 MB each that the runs view never uses)
        env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"},
    )
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as response:
                if response.status == 200:
                    return proc
        except OSError:
            time.sleep(1)
    os.killpg(proc.pid, signal.SIGTERM)
    raise RuntimeError(f"mlflow ui on port {port} did not answer /health within {timeout:.0f} s")


def render(url: str, screenshot: Path | None = None, budget_ms: int = 30_000) -> str:
    """The DOM of `url` after its scripts ran (Chromium's virtual time), and optionally a screenshot."""
    chrome = browser()
    if chrome is None:
        raise RuntimeError(f"no browser: install Debian's chromium (looked for {', '.join(BROWSERS)})")
    with tempfile.TemporaryDirectory() as profile:  # a fresh profile: nothing saved from earlier visits
        flags = [chrome, "--headless=new", "--no-sandbox", "--disable-gpu", f"--user-data-dir={profile}"]
        flags += ["--window-size=1600,1000", f"--virtual-time-budget={budget_ms}"]
        dom = subprocess.run([*flags, "--dump-dom", url], capture_output=True, text=True, timeout=300).stdout
        if screenshot is not None:
            screenshot.parent.mkdir(parents=True, exist_ok=True)
            subprocess.run([*flags, f"--screenshot={screenshot}", url], capture_output=True, timeout=300)
    return dom


def check(uri: str, env: str, screenshot: Path | None) -> list[str]:
    """Serve `uri`, open the printed runs-view link of `env`, return what is missing (empty: the check passes)."""
    from oprl_cli.registry import probe
    from oprl_cli.runner import experiment_name, store_runs_view
    from oprl_cli.tables.report import latest_sweep
    from oprl_cli.tracking import Tracker, runs_view

    tracker = Tracker(uri)
    experiment_id = tracker.find_experiment(experiment_name(env))
    sweep = latest_sweep(tracker, env, with_children=True)
    if experiment_id is None or sweep is None:
        return [f"no sweep of {env} with children in {uri}: run `make run` (or `oprl compare baselines`) first"]
    runs = tracker.search_runs(experiment_name(env))
    children = [r.info.run_name for r in runs if r.data.tags.get("mlflow.parentRunId") == sweep.info.run_id]
    main = probe(env).objective_names[0]
    if not tracker.has_view(experiment_id):  # a store older than the view: store it as a sweep would
        print("the experiment has no oprl runs view yet (made before it existed); storing it")
        store_runs_view(tracker, env)
    port = _free_port()
    url = runs_view(uri, experiment_id).replace("http://127.0.0.1:5000", f"http://127.0.0.1:{port}")
    proc = serve(uri, port)
    try:
        dom = render(url, screenshot)
    finally:
        os.killpg(proc.pid, signal.SIGTERM)  # `mlflow ui` runs uvicorn and its workers in its session
        proc.wait()
    shown = set(re.findall(r"(?:delivery|doom|mo-?[\w-]*)__[\w.-]+", dom))
    missing = [] if sweep.info.run_name in shown else [f"the sweep run {sweep.info.run_name}"]
    absent = [name for name in children if name not in shown]
    # the table renders the rows that fit the window: most children must be there, by name
    if len(absent) > max(0, len(children) - 15):
        missing.append(f"{len(absent)} of the sweep's {len(children)} children (e.g. {absent[0]})")
    if f'col-id="metrics.`eval/{main}`"' not in dom:
        missing.append(f"the column eval/{main} (the main objective's greedy evaluation)")
    print(f"opened {url}: {len(shown)} run names on the page; sweep {sweep.info.run_name}, {len(children)} children")
    return missing


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="mlruns", help="a local store folder (holding mlflow.db) or a URI")
    parser.add_argument("--env", default="delivery")
    parser.add_argument("--screenshot", type=Path, default=Path("results/browser/runs-view.png"))
    args = parser.parse_args()
    store = Path(args.store)
    uri = f"sqlite:///{(store / 'mlflow.db').resolve()}" if store.is_dir() else args.store
    missing = check(uri, args.env, args.screenshot)
    for what in missing:
        print(f"missing on the page: {what}")
    print(("FAIL" if missing else "PASS") + f": screenshot {args.screenshot}")
    return 1 if missing else 0


if __name__ == "__main__":
    sys.exit(main())
