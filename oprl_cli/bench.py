"""`oprl bench`: throughput, scaling and overhead, each figure beside the limit it is measured against.

Every figure is the median of `repeats` runs with its spread (min-max). Sections:
- delivery: raw env steps/s (one env; the trainer's vector form), trainer env steps/s per scheme, the
  learner ceiling (what DQN's own updates alone would allow), ratios;
- population: member env steps/s of P = 1, 8, 45 delivery children trained as one population, against
  P = 1 (oprl_cli/bench_population.py);
- doom: raw env steps/s with 1 and 2 pinned processes, A2C end-to-end env steps/s (main-only in its
  variants; OP-RL against it, with its WeightUpdates' share of the loop), the A2C learner ceiling, one
  WeightUpdate on the committed Doom buffer per fit, ratios;
- balancer: one OP-RL WeightUpdate phase and the OP-Pareto ranking as the buffer size M grows, with the
  fitted growth exponent (log-log slope);
- tracking: the share of a quick run's wall time spent in MLflow calls;
- memory: peak resident memory of a quick run and of a sweep worker;
- sweep (only with `--only sweep`: ~40+ min at full size): the wall time of the paper-budget delivery
  sweep (bench_population.py).
Results go to `<out>/bench.json`, `<out>/README.md`, and an MLflow run of experiment `oprl-bench`.
The delivery and doom sections live in bench_envs.py, the population section in bench_population.py;
what they share (Figure, Sizes) in bench_base.py.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from oprl_cli.bench_base import Figure, Sizes, delivery_cfg, median_time
from oprl_cli.bench_envs import bench_delivery, bench_doom
from oprl_cli.bench_population import bench_population, bench_sweep

if TYPE_CHECKING:
    from mlflow import MlflowClient

SECTIONS = ("delivery", "population", "doom", "balancer", "tracking", "memory")
"""What `oprl bench` runs without `--only`."""
OPTIONAL = ("sweep",)
"""Sections run only when named with `--only`."""


# -- OP-RL balancer ------------------------------------------------------------------------------------------
def _filled_oprl(m: int, weight_updates: int):
    """An OP-RL scheme on charging & delivery whose buffer holds `m` synthetic trajectories."""
    from gymnasium import spaces

    from oprl_cli.balance import Trajectory, make_scheme
    from oprl_cli.env_info import env_info
    from oprl_cli.experiments import resolve
    from oprl_cli.registry import make_env

    cfg = resolve(
        "delivery",
        "quick",
        {
            "scheme.name": "oprl",
            "scheme.oprl.capacity": m,
            "scheme.oprl.retain": m // 2,
            "scheme.oprl.weight_updates": weight_updates,
        },
    )
    info = env_info(make_env(cfg))
    rng = np.random.default_rng(0)
    scheme = make_scheme(cfg.scheme, info, np.random.default_rng(1))
    assert isinstance(info.observation_space, spaces.Box)  # charging & delivery's flat state
    dim = info.observation_space.shape[0]
    for _ in range(m):
        n = int(rng.integers(5, 30))  # rewarding steps of one episode
        obs = rng.random((n, dim), dtype=np.float32)
        rewards = np.zeros((n, info.reward_dim), np.float32)
        rewards[np.arange(n), rng.integers(0, info.reward_dim, size=n)] = 1.0
        scheme.observe_episode(Trajectory(obs, rng.integers(0, 4, size=n), rewards, 100))
    return scheme


def bench_balancer(sizes: Sizes) -> list[Figure]:
    from oprl_cli.balance.op_pareto import dominance_matrix, front_ranks

    figures, phase, ranking = [], [], []
    for m in sizes.buffer_sizes:
        returns = _filled_oprl(m, 1).buffer.return_matrix()

        def ranking_of(r: np.ndarray = returns) -> np.ndarray:
            return front_ranks(dominance_matrix(r))

        rank = median_time(ranking_of, sizes.repeats)
        times = []
        for _ in range(sizes.repeats):
            scheme = _filled_oprl(m, sizes.weight_updates)
            start = time.perf_counter()
            scheme.update()
            times.append(time.perf_counter() - start)
        ranking.append(float(np.median(rank)))
        phase.append(float(np.median(times)))
        figures.append(Figure("balancer", f"OP-Pareto ranking, M = {m}", "s", rank))
        figures.append(
            Figure(
                "balancer",
                f"WeightUpdate phase ({sizes.weight_updates} updates), M = {m}",
                "s",
                times,
                notes="ranking + pair sampling + Bradley-Terry steps + retention",
            )
        )
    for label, series in (("OP-Pareto ranking", ranking), ("WeightUpdate phase", phase)):
        slope = growth_exponent(sizes.buffer_sizes, series)
        figures.append(
            Figure("balancer", f"{label}: fitted growth exponent (time ~ M^k)", "k", [slope], notes="log-log fit")
        )
    return figures


def growth_exponent(sizes: Sequence[float], times: Sequence[float]) -> float:
    """k of time ~ size^k: the slope of the least-squares line through (log size, log time)."""
    return float(np.polyfit(np.log(np.asarray(sizes, float)), np.log(np.asarray(times, float)), 1)[0])


# -- tracking overhead ---------------------------------------------------------------------------------------
class _TimedClient:
    """Wraps an MlflowClient and adds up the time spent in its calls."""

    def __init__(self, client: Any):
        self._client, self.seconds, self.calls = client, 0.0, 0

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._client, name)
        if not callable(attr):
            return attr

        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return attr(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - start
                self.calls += 1

        return timed


def bench_tracking(sizes: Sizes) -> list[Figure]:
    from oprl_cli.runner import execute, experiment_name
    from oprl_cli.tracking import Tracker

    shares, notes = [], ""
    for r in range(sizes.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            tracker = Tracker(f"sqlite:///{Path(tmp) / 'mlflow.db'}")
            tracker.experiment_id(experiment_name("delivery"))  # the store exists, as after the first run
            timed = _TimedClient(tracker.client)
            tracker.client = cast("MlflowClient", timed)  # duck-types it: every call goes through __getattr__
            cfg = delivery_cfg(sizes, "oprl", seed=r)
            start = time.perf_counter()
            execute(cfg, tracker, "oprl bench")
            wall = time.perf_counter() - start
            shares.append(timed.seconds / wall)
            notes = f"{timed.calls} MLflow calls, {timed.seconds:.2f} s of {wall:.1f} s (last repeat)"
    return [
        Figure(
            "tracking", "MLflow share of a quick OP-RL run's wall time", "share", shares, notes=notes + "; target < 3%"
        )
    ]


# -- memory --------------------------------------------------------------------------------------------------
def _child_peak_mb(args: list[str]) -> float:
    """Peak RSS of the largest process of a command (it and the descendants it waited for)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    subprocess.run(args, check=True, capture_output=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    if after <= before:
        raise RuntimeError("peak RSS not larger than an earlier child's: run the memory section first")
    return after / 1024


def bench_memory(sizes: Sizes) -> list[Figure]:
    from oprl_cli.runner import experiment_name
    from oprl_cli.tracking import Tracker

    with tempfile.TemporaryDirectory() as tmp:
        store = f"sqlite:///{Path(tmp) / 'mlruns' / 'mlflow.db'}"
        oprl = [sys.executable, "-c", "from oprl_cli.cli import main; main()"]
        sets = ["--set", f"total_steps={sizes.train_steps}"]
        run_mb = _child_peak_mb([*oprl, "train", "--scheme", "oprl", *sets, "--tracking-uri", store])
        sweep = [*oprl, "compare", "baselines", "--only", "dynamic", "--seeds", "1", "--workers", "2"]
        subprocess.run([*sweep, "--tracking-uri", store, "--budget", "quick"], check=True, capture_output=True)
        tracker = Tracker(store)
        workers = [
            r.data.metrics["perf/peak_rss_mb"]
            for r in tracker.search_runs(experiment_name("delivery"))
            if "perf/peak_rss_mb" in r.data.metrics and r.data.tags.get("scheme") == "dynamic"
        ]
    return [
        Figure("memory", "peak RSS of `oprl train --scheme oprl` (quick)", "MB", [run_mb]),
        Figure(
            "memory",
            "peak RSS of a sweep worker (after each of its children)",
            "MB",
            workers,
            notes="6 eq. (10) children on 2 workers; the largest of these is the worker's peak",
        ),
    ]


BENCHES = {
    "delivery": bench_delivery,
    "population": bench_population,
    "doom": bench_doom,
    "balancer": bench_balancer,
    "tracking": bench_tracking,
    "memory": bench_memory,
    "sweep": bench_sweep,
}


@dataclass
class BenchResult:
    figures: list[Figure]
    sizes: Sizes
    machine: dict[str, Any] = field(default_factory=dict)


def run(sections: list[str], sizes: Sizes, on_section: Callable[[str], None] = lambda s: None) -> BenchResult:
    import torch

    torch.set_num_threads(1)
    figures: list[Figure] = []
    for name in ("memory", *[s for s in sections if s != "memory"]) if "memory" in sections else sections:
        on_section(name)
        figures.extend(BENCHES[name](sizes))
    machine = {
        "cores": len(os.sched_getaffinity(0)),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "platform": platform.platform(),
        # the kernels oneDNN picks (and so, e.g., what channels-last convolutions gain) depend on the CPU
        "cpu": f"{_cpu_model()}, torch {torch.backends.cpu.get_cpu_capability()}",
    }
    return BenchResult(figures, sizes, machine)


def _cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), or the platform's processor string elsewhere."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def write(result: BenchResult, out: Path, command: str) -> list[Path]:
    import pandas as pd

    out.mkdir(parents=True, exist_ok=True)
    rows = [f.row() for f in result.figures]
    payload = {"command": command, "sizes": asdict(result.sizes), "machine": result.machine, "figures": rows}
    (out / "bench.json").write_text(json.dumps(payload, indent=2) + "\n")
    frame = pd.DataFrame(rows).drop(columns=["section"])
    lines = [
        "# oprl bench",
        "",
        f"Regenerate: `{command}` (median and min-max of repeats; ratio = median / limit, both measured in the same run).",
        "",
        f"Machine: {result.machine}",
        "",
    ]
    for section in dict.fromkeys(f.section for f in result.figures):
        part = frame[[r["section"] == section for r in rows]]
        lines += [f"## {section}", "", part.to_markdown(index=False), ""]
    (out / "README.md").write_text("\n".join(lines))
    return [out / "bench.json", out / "README.md"]


def metric_key(figure: Figure) -> str:
    safe = "".join(c if c.isalnum() else "_" for c in figure.name).strip("_")
    while "__" in safe:
        safe = safe.replace("__", "_")
    return f"bench/{figure.section}/{safe}"[:250]
