"""`oprl bench --only population`: env steps/s of population training against the single-run trainer.

Each figure trains the first P children of the paper's charging & delivery grid (main, fixed, dynamic and
OP-RL members mixed, as `oprl compare` packs them) as ONE population in a fresh process on one core, and
reports member env steps per second of the training loop (evaluation excluded) and the process's peak
resident memory. The limit is P = 1 (the single-run trainer: `oprl train` is a population of one)
measured in the same bench run, so the ratio is the speed-up over running the P children one by one.
"""

from __future__ import annotations

import json
import subprocess
import sys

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
