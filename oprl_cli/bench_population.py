"""`oprl bench --only population`: env steps/s of population training against the single-run trainer;
`oprl bench --only sweep`: the wall time of a whole delivery sweep as `oprl compare` runs it.

Each figure trains the first P children of the paper's charging & delivery grid (main, fixed, dynamic and
OP-RL members mixed, as `oprl compare` packs them) as ONE population in a fresh process on one core, and
reports member env steps per second of the training loop (evaluation excluded) and the process's peak
resident memory. The limit is P = 1 (the single-run trainer: `oprl train` is a population of one)
measured in the same bench run, so the ratio is the speed-up over running the P children one by one.

The sweep section runs `oprl compare baselines --env delivery` at `Sizes.sweep_budget` (the paper budget:
45 children of 400,000 env steps at 3 seeds; ~40+ min on 2 cores, so it is not in the default set of
sections) into a fresh store with the default workers and packing, once, and reports its wall time against
issue 17's target (25 min for the 45 paper children) and the member env steps/s it sustained. The doom
section runs the same command on a Doom grid (`bench_doom_sweep`): a sweep of 2 children against one alone.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from oprl_cli.bench_base import Figure, Sizes

POPULATIONS = (1, 8, 45)

_CHILD = """
import dataclasses, json, resource, sys, torch
from oprl_cli.experiments import expand
from oprl_cli.trainer import MemberSpec, train_population
torch.set_num_threads(1)
p, steps = int(sys.argv[1]), int(sys.argv[2])
children = [c for _, c in expand("delivery", "paper")][:p]
specs = [MemberSpec(dataclasses.replace(c, total_steps=steps, eval_episodes=1)) for c in children]
results = train_population(specs)
wall = max(r.wall_seconds for r in results)
print(json.dumps({"sps": p * steps / wall, "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def _measure(p: int, steps: int) -> dict[str, float]:
    """One population of `p` in a fresh process with one torch thread."""
    cmd = [sys.executable, "-c", _CHILD, str(p), str(steps)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def bench_population(sizes: Sizes) -> list[Figure]:
    steps = sizes.population_steps
    runs = {p: [_measure(p, steps) for _ in range(sizes.repeats)] for p in POPULATIONS}
    single = sorted(r["sps"] for r in runs[1])[len(runs[1]) // 2]
    figures = []
    for p, measured in runs.items():
        figures.append(
            Figure(
                "population",
                f"population of {p}, member env steps/s",
                "env steps/s",
                [r["sps"] for r in measured],
                "single-run trainer (P = 1)" if p > 1 else "",
                single if p > 1 else None,
                notes=f"first {p} children of the paper grid, {steps} env steps each, one core",
            )
        )
        figures.append(
            Figure(
                "population",
                f"population of {p}, peak RSS",
                "MB",
                [r["rss_mb"] for r in measured],
                notes="target < 2,000 MB at P = 45",
            )
        )
    return figures


SWEEP_TARGET_MIN = 25.0
"""Issue 17's target for the 45 paper-budget delivery children on 2 cores."""


def _timed_compare(
    env: str, budget: str, seeds: int, only: tuple[str, ...], experiments: Path | None = None
) -> tuple[float, int, int]:
    """`oprl compare baselines` in a process of its own into a fresh store, default workers and packing:
    (wall seconds, the env steps its children recorded, children), every child FINISHED."""
    from oprl_cli.experiments import expand
    from oprl_cli.runner import experiment_name
    from oprl_cli.tracking import MLFLOW_PARENT_RUN_ID, Tracker

    args = [arg for grid in only for arg in ("--only", grid)]
    args += ["--experiments", str(experiments)] if experiments else []
    n = len(expand(env, budget, seeds, list(only) or None, experiments))
    with tempfile.TemporaryDirectory() as tmp:
        store = f"sqlite:///{Path(tmp) / 'mlflow.db'}"
        cmd = [sys.executable, "-c", "from oprl_cli.cli import main; main()", "compare", "baselines"]
        cmd += ["--env", env, "--budget", budget, "--seeds", str(seeds), *args]
        start = time.perf_counter()
        subprocess.run([*cmd, "--tracking-uri", store], check=True, capture_output=True)
        wall = time.perf_counter() - start
        runs = Tracker(store).search_runs(experiment_name(env))
        finished = [r for r in runs if MLFLOW_PARENT_RUN_ID in r.data.tags]
        if len(finished) != n or any(r.info.status != "FINISHED" for r in finished):
            raise RuntimeError(f"the benched sweep left {len(finished)} of {n} children, not all FINISHED")
        return wall, sum(int(r.data.tags["env_steps"]) for r in finished), n  # what the children ran, as recorded


def bench_sweep(sizes: Sizes) -> list[Figure]:
    wall, member_steps, n = _timed_compare("delivery", sizes.sweep_budget, sizes.sweep_seeds, sizes.sweep_only)
    what = f"{n} children, {sizes.sweep_budget} budget, {sizes.sweep_seeds} seed(s), default workers"
    target = SWEEP_TARGET_MIN if sizes.sweep_budget == "paper" and n == 45 else None
    return [
        Figure(
            "sweep",
            f"delivery sweep ({sizes.sweep_budget} budget), wall time",
            "min",
            [wall / 60],
            "issue 17's target" if target else "",
            target,
            notes=what + (" (ratio > 1: slower than the target)" if target else ""),
        ),
        Figure("sweep", "delivery sweep, member env steps/s", "env steps/s", [member_steps / wall], notes=what),
    ]


def bench_doom_sweep(sizes: Sizes) -> list[Figure]:
    """Issue 36: one Doom sweep of 2 main-only children (`oprl compare`, default workers: placed by cost, so on
    2 cores one at a time) against one child alone, as the same command runs it, in total env steps/s."""
    import tomllib

    import tomli_w

    from oprl_cli.experiments import default_experiments_path

    data = tomllib.loads(default_experiments_path().read_text())
    data["doom"]["budgets"]["bench"] = {"total_steps": sizes.doom_train_steps}
    with tempfile.TemporaryDirectory() as tmp:
        experiments = Path(tmp) / "experiments.toml"
        experiments.write_text(tomli_w.dumps(data))
        rates = {}
        for seeds in (1, 2):
            wall, steps, _ = _timed_compare("doom", "bench", seeds, ("main:gamma0.95",), experiments)
            rates[seeds] = steps / wall
    what = f"{sizes.doom_train_steps:,} env steps a child, the greedy evaluation and each child's start included"
    return [
        Figure("doom", "Doom sweep of 1 child (oprl compare), env steps/s", "env steps/s", [rates[1]], notes=what),
        Figure(
            "doom",
            "Doom sweep of 2 children (oprl compare), total env steps/s",
            "env steps/s",
            [rates[2]],
            "the sweep of 1 child",
            rates[1],
            what + "; target >= 1.0x one child alone",
        ),
    ]
