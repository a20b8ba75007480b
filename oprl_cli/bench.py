"""`oprl bench`: throughput, scaling and overhead, each figure beside the limit it is measured against.

Every figure is the median of `repeats` runs with its spread (min-max). Sections:
- delivery: raw env steps/s (one env; the trainer's vector form), trainer env steps/s per scheme, the
  learner ceiling (what DQN's own updates alone would allow), ratios;
- population: member env steps/s of P = 1, 8, 45 delivery children trained as one population, against
  P = 1 (oprl_cli/bench_population.py);
- doom: raw env steps/s with 1 and 2 pinned processes, A2C end-to-end env steps/s, the A2C learner
  ceiling, ratios;
- balancer: one OP-RL WeightUpdate phase and the OP-Pareto ranking as the buffer size M grows, with the
  fitted growth exponent (log-log slope);
- tracking: the share of a quick run's wall time spent in MLflow calls;
- memory: peak resident memory of a quick run and of a sweep worker.
Results go to `<out>/bench.json`, `<out>/README.md`, and an MLflow run of experiment `oprl-bench`.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SECTIONS = ("delivery", "population", "doom", "balancer", "tracking", "memory")


@dataclass
class Figure:
    section: str
    name: str
    unit: str
    values: list[float]
    limit: str = ""
    """What the figure is measured against (the ratio's denominator), when it has one."""
    limit_value: float | None = None
    notes: str = ""

    @property
    def median(self) -> float:
        return float(statistics.median(self.values))

    @property
    def ratio(self) -> float | None:
        return self.median / self.limit_value if self.limit_value else None

    def row(self) -> dict[str, Any]:
        return {
            "section": self.section,
            "figure": self.name,
            "median": round(self.median, 4),
            "min": round(min(self.values), 4),
            "max": round(max(self.values), 4),
            "unit": self.unit,
            "repeats": len(self.values),
            "against": self.limit,
            "limit": None if self.limit_value is None else round(self.limit_value, 4),
            "ratio": None if self.ratio is None else round(self.ratio, 3),
            "notes": self.notes,
        }


@dataclass
class Sizes:
    """How much each measurement does (`quick` keeps the whole bench to a couple of minutes)."""

    repeats: int = 3
    env_steps: int = 20_000
    train_steps: int = 20_000
    doom_env_steps: int = 5_000
    doom_train_steps: int = 40_000
    update_repeats: int = 200
    buffer_sizes: tuple[int, ...] = (100, 300, 1000, 3000)
    weight_updates: int = 200
    """Bradley-Terry steps per WeightUpdate phase (delivery's setting in experiments.toml)."""
    population_steps: int = 6_000
    """Env steps per member in the population section (learning starts at 1,000)."""

    @classmethod
    def quick(cls) -> Sizes:
        return cls(
            repeats=3,
            env_steps=5_000,
            train_steps=5_000,
            doom_env_steps=2_000,
            doom_train_steps=8_000,
            update_repeats=50,
            buffer_sizes=(100, 300, 1000, 3000),
            weight_updates=20,
            population_steps=2_000,
        )


def _median_time(fn: Callable[[], Any], repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        out.append(time.perf_counter() - start)
    return out


# -- charging & delivery -------------------------------------------------------------------------------------
def _delivery_cfg(sizes: Sizes, scheme: str, **overrides: Any):
    from oprl_cli.config import resolve

    return resolve("delivery", "quick", {"scheme.name": scheme, "total_steps": sizes.train_steps, **overrides})


def _raw_env_sps(cfg, steps: int, n_envs: int) -> float:
    from oprl_cli.registry import make_env
    from oprl_cli.vec_env import SyncVecEnv

    venv = SyncVecEnv([lambda: make_env(cfg)] * n_envs)
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    n = int(venv.envs[0].action_space.n)
    actions = rng.integers(n, size=(steps // n_envs, n_envs))
    start = time.perf_counter()
    for a in actions:
        venv.step(a)
    elapsed = time.perf_counter() - start
    venv.close()
    return steps // n_envs * n_envs / elapsed


def _single_env_sps(cfg, steps: int) -> float:
    from envs import random_policy_rate
    from oprl_cli.registry import make_env

    return random_policy_rate(make_env(cfg), steps)


def _trainer_sps(cfg) -> tuple[float, dict[str, float]]:
    """Env steps/s of the training loop alone (no tracking; evaluation excluded) and its time shares."""
    from oprl_cli.trainer import train

    shares: dict[str, list[float]] = {}

    def log(metrics: dict[str, float], step: int) -> None:
        for k, v in metrics.items():
            if k.startswith("perf/share_"):
                shares.setdefault(k.removeprefix("perf/share_"), []).append(v)

    result = train(cfg, log)
    return result.env_steps / result.wall_seconds, {k: float(np.mean(v)) for k, v in shares.items()}


def _learner_ceiling(cfg, repeats: int) -> tuple[float, float]:
    """(median seconds per learner update, env steps per update) with a full replay / real rollout."""
    from oprl_cli.trainer import build
    from oprl_cli.vec_env import make_vec_env

    info, scheme, learner = build(cfg)
    venv = make_vec_env(cfg)
    obs, _ = venv.reset(seed=cfg.seed)
    steps = 0
    # fill the learner's storage with real transitions until an update is due
    while True:
        actions = learner.act([obs], [steps])[0]
        step = venv.step(actions)
        learner.observe(0, obs, actions, step)
        obs = step.obs
        before, steps = steps, steps + cfg.n_envs
        if learner.updates_due(0, before, steps) and (cfg.learner != "dqn" or steps >= 5_000):
            break
    times = []
    for _ in range(repeats):
        batch = learner.next_batch(0)
        start = time.perf_counter()
        learner.update({0: batch}, [scheme])
        times.append(time.perf_counter() - start)
        if cfg.learner == "a2c":  # a fresh rollout for the next timing
            while not learner.updates_due(0, 0, 0):
                actions = learner.act([obs], [steps])[0]
                step = venv.step(actions)
                learner.observe(0, obs, actions, step)
                obs = step.obs
    venv.close()
    if cfg.learner == "a2c":
        per_update = cfg.a2c.n_steps * cfg.n_envs
    else:
        per_update = cfg.dqn.train_freq / cfg.dqn.gradient_steps
    return float(np.median(times)), float(per_update)


def bench_delivery(sizes: Sizes) -> list[Figure]:
    figures = []
    cfg = _delivery_cfg(sizes, "main")
    single = [_single_env_sps(cfg, sizes.env_steps) for _ in range(sizes.repeats)]
    figures.append(Figure("delivery", "raw env, 1 env (random actions)", "env steps/s", single))
    vec = [_raw_env_sps(cfg, sizes.env_steps, 8) for _ in range(sizes.repeats)]
    figures.append(Figure("delivery", "raw env, SyncVecEnv of 8", "env steps/s", vec))
    seconds, per_update = _learner_ceiling(cfg, sizes.update_repeats)
    ceiling = per_update / seconds
    figures.append(
        Figure(
            "delivery",
            "DQN learner ceiling (update alone x env steps per update)",
            "env steps/s",
            [ceiling],
            notes=f"one update (batch {cfg.dqn.batch_size}) {seconds * 1000:.3f} ms median of {sizes.update_repeats}",
        )
    )
    schemes = {"main": {}, "fixed": {"scheme.weights": (0.7, 0.3)}, "dynamic": {"scheme.delta": 9.0}, "oprl": {}}
    for scheme, extra in schemes.items():
        runs = [_trainer_sps(_delivery_cfg(sizes, scheme, **extra)) for _ in range(sizes.repeats)]
        sps = [r[0] for r in runs]
        shares = {k: round(float(np.mean([r[1].get(k, 0.0) for r in runs])), 3) for k in runs[0][1]}
        top = ", ".join(f"{k} {v:.0%}" for k, v in sorted(shares.items(), key=lambda kv: -kv[1])[:4])
        figures.append(
            Figure(
                "delivery",
                f"trainer, {scheme} / raw single env",
                "env steps/s",
                sps,
                "raw env, 1 env",
                float(np.median(single)),
                notes=f"loop time: {top}",
            )
        )
        figures.append(
            Figure("delivery", f"trainer, {scheme} / learner ceiling", "env steps/s", sps, "learner ceiling", ceiling)
        )
        if scheme == "oprl":
            balance = [r[1].get("balance", 0.0) for r in runs]
            figures.append(
                Figure(
                    "delivery", "OP-RL balancer share of loop time (M = 300)", "share", balance, notes="target < 20%"
                )
            )
    return figures


# -- Doom ----------------------------------------------------------------------------------------------------
def bench_doom(sizes: Sizes) -> list[Figure]:
    from envs.doom.report import parallel_steps_per_second
    from oprl_cli.config import resolve

    cores = sorted(os.sched_getaffinity(0))
    # each in a fresh process pinned with its engine to one core (run in this process after the other
    # sections, the same loop gave about half: 2,352 vs 5,155 env steps/s per process)
    one = [parallel_steps_per_second(cores[:1], sizes.doom_env_steps) for _ in range(sizes.repeats)]
    figures = [Figure("doom", "raw env, 1 pinned process", "env steps/s", one)]
    if len(cores) >= 2:
        two = [parallel_steps_per_second(cores[:2], sizes.doom_env_steps) for _ in range(sizes.repeats)]
        figures.append(
            Figure(
                "doom", "raw env, 2 pinned processes (total)", "env steps/s", two, "2 x one process", 2 * np.median(one)
            )
        )
        raw_limit, raw_name = float(np.median(two)), "raw env, 2 pinned processes"
    else:
        raw_limit, raw_name = float(np.median(one)), "raw env, 1 pinned process"
    default = resolve("doom", "quick", _doom_main(sizes))
    # issue 8's cut: a second torch thread for the learner while the env workers wait (with OpenMP's idle
    # spin shortened, oprl_cli/__init__.py); one thread, the setting before the cut, is measured beside it
    variants = [(f"torch_threads={default.torch_threads}", default)]
    if default.torch_threads != 1:
        variants.append(("torch_threads=1", resolve("doom", "quick", {**_doom_main(sizes), "torch_threads": 1})))
    ceilings = {}
    for label, cfg in variants:
        seconds, per_update = _learner_ceiling(cfg, max(5, sizes.update_repeats // 5))
        ceilings[label] = per_update / seconds
        figures.append(
            Figure(
                "doom",
                f"A2C learner ceiling, {label} (update alone x env steps per update)",
                "env steps/s",
                [ceilings[label]],
                notes=f"one update ({cfg.a2c.n_steps} steps x {cfg.n_envs} envs) {seconds * 1000:.1f} ms median",
            )
        )
    # interleaved (A, B, A, B, ...): a slower spell of this shared machine hits both settings alike
    runs: dict[str, list[tuple[float, dict[str, float]]]] = {label: [] for label, _ in variants}
    for _ in range(sizes.repeats):
        for label, cfg in variants:
            runs[label].append(_trainer_sps(cfg))
    for label, cfg in variants:
        sps = [r[0] for r in runs[label]]
        shares = {k: float(np.mean([r[1].get(k, 0.0) for r in runs[label]])) for k in runs[label][0][1]}
        top = ", ".join(f"{k} {v:.0%}" for k, v in sorted(shares.items(), key=lambda kv: -kv[1])[:4])
        note = f"16 envs, {cfg.env_workers} env workers; loop time: {top}; target >= 1,500 env steps/s"
        figures.append(
            Figure("doom", f"A2C trainer (main), {label} / {raw_name}", "env steps/s", sps, raw_name, raw_limit, note)
        )
        figures.append(
            Figure(
                "doom",
                f"A2C trainer (main), {label} / its learner ceiling",
                "env steps/s",
                sps,
                "ceiling",
                ceilings[label],
            )  # fmt: skip
        )
    if len(variants) == 2:
        (new_label, _), (old_label, _) = variants
        ratio = float(np.median([r[0] for r in runs[new_label]]) / np.median([r[0] for r in runs[old_label]]))
        figures.append(
            Figure(
                "doom",
                f"A2C trainer speed-up, {new_label} over {old_label} (issue 8's cut)",
                "ratio",
                [ratio],
                notes="medians of the interleaved runs above",
            )
        )
    return figures


def _doom_main(sizes: Sizes) -> dict[str, Any]:
    return {"scheme.name": "main", "total_steps": sizes.doom_train_steps}


# -- OP-RL balancer ------------------------------------------------------------------------------------------
def _filled_oprl(m: int, weight_updates: int):
    """An OP-RL scheme on charging & delivery whose buffer holds `m` synthetic trajectories."""
    from oprl_cli.balance import Trajectory, make_scheme
    from oprl_cli.config import resolve
    from oprl_cli.registry import env_info, make_env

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
        rank = _median_time(lambda r=returns: front_ranks(dominance_matrix(r)), sizes.repeats)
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
    ms = np.log(np.asarray(sizes.buffer_sizes, float))
    for label, series in (("OP-Pareto ranking", ranking), ("WeightUpdate phase", phase)):
        slope = float(np.polyfit(ms, np.log(series), 1)[0])
        figures.append(
            Figure("balancer", f"{label}: fitted growth exponent (time ~ M^k)", "k", [slope], notes="log-log fit")
        )
    return figures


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
    from oprl_cli.runner import execute
    from oprl_cli.tracking import Tracker

    shares, notes = [], ""
    for r in range(sizes.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            tracker = Tracker(f"sqlite:///{Path(tmp) / 'mlflow.db'}")
            tracker.experiment_id("oprl-delivery")  # the store exists, as after the first run
            timed = _TimedClient(tracker.client)
            tracker.client = timed
            cfg = _delivery_cfg(sizes, "oprl", seed=r)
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
            for r in tracker.search_runs("oprl-delivery")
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


def bench_population(sizes: Sizes) -> list[Figure]:
    from oprl_cli.bench_population import bench_population as bench

    return bench(sizes)


BENCHES = {
    "delivery": bench_delivery,
    "population": bench_population,
    "doom": bench_doom,
    "balancer": bench_balancer,
    "tracking": bench_tracking,
    "memory": bench_memory,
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
    }
    return BenchResult(figures, sizes, machine)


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
