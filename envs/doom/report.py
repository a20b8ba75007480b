"""Measures the Doom scenario and writes results/doom/scenario/: throughput, scripted and random agents, view PNGs.

    python -m envs.doom.report --out results/doom/scenario            # ~2 minutes on 2 cores

Throughput is the env's own step (engine, frame skip 4, screen downsampling, reward vector) under a random
policy: one process pinned to a core, and two pinned processes stepping together; median of repeats.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import pandas as pd

from envs import random_policy_rate
from envs.doom.env import DoomDefendLineAcidEnv
from envs.doom.render import preview, save_png
from envs.doom.scenario import Scenario
from envs.doom.scripted import ScriptedAgent, play


def random_steps_per_second(cpu: int | None, steps: int, seed: int = 0, barrier=None) -> float:
    """Env steps per second of a uniform random policy (episodes reset as they end)."""
    return random_policy_rate(DoomDefendLineAcidEnv(cpu=cpu), steps, seed, barrier)


def _worker(cpu: int, steps: int, barrier, queue) -> None:
    os.sched_setaffinity(0, {cpu})  # this process and its engine on one core
    queue.put(random_steps_per_second(cpu, steps, seed=cpu, barrier=barrier))


def parallel_steps_per_second(cpus: list[int], steps: int) -> float:
    """Total env steps per second of one pinned process per core in `cpus`, started together."""
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(len(cpus)), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(cpu, steps, barrier, queue)) for cpu in cpus]
    for p in procs:
        p.start()
    rates = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(rates)


def agent_episodes(kind: str, episodes: int, seed0: int = 1000) -> pd.DataFrame:
    """`episodes` full-rules episodes of the scripted or a uniform random agent (seeds seed0, seed0+1, ...)."""
    env = DoomDefendLineAcidEnv(privileged=kind == "scripted")
    rows = []
    if kind == "scripted":
        agent = ScriptedAgent(env.scenario)
        rows = [play(env, agent, seed=seed0 + i) for i in range(episodes)]
    else:
        rng = np.random.default_rng(seed0)
        for i in range(episodes):
            env.reset(seed=seed0 + i)
            totals, steps, done, terminated = np.zeros(3), 0, False, False
            while not done:
                _, reward, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
                totals += reward
                steps += 1
                done = terminated or truncated
            rows.append(dict(zip(env.objective_names, totals, strict=True), steps=steps, died=float(terminated)))
    env.close()
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("results/doom/scenario"))
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per throughput repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    cores = sorted(os.sched_getaffinity(0))

    single = [parallel_steps_per_second(cores[:1], args.steps) for _ in range(args.repeats)]
    double = [parallel_steps_per_second(cores[:2], args.steps) for _ in range(args.repeats)] if len(cores) > 1 else []
    scripted = agent_episodes("scripted", args.episodes)
    random = agent_episodes("random", args.episodes)

    env = DoomDefendLineAcidEnv()
    obs, _ = env.reset(seed=0)
    for _ in range(6):
        obs, *_ = env.step(0)
    env.close()
    save_png(obs["screen"], args.out / "agent_view.png", scale=4)
    preview(args.out / "human_view.png", Scenario(), steps=6)
    preview(args.out / "human_corridor.png", Scenario(), steps=10, turns=7)

    def table(df: pd.DataFrame) -> str:
        summary = pd.DataFrame({"mean": df.mean(), "std": df.std(ddof=1), "min": df.min(), "max": df.max()})
        return summary.round(2).to_markdown()

    lines = [
        "# The Doom scenario (`oprl/DoomDefendLineAcid-v0`), measured",
        "",
        "Regenerate: `.venv/bin/python -m envs.doom.report --out results/doom/scenario` "
        f"(machine: {platform.machine()}, {len(cores)} cores available, {time.strftime('%Y-%m-%d')}).",
        "",
        "## Random-policy env steps per second (frame skip 4, 84x84 grayscale, reward vector)",
        "",
        f"- one process pinned to a core: median {statistics.median(single):,.0f} "
        f"(repeats: {', '.join(f'{r:,.0f}' for r in single)})",
    ]
    if double:
        lines.append(
            f"- two pinned processes together (total): median {statistics.median(double):,.0f} "
            f"(repeats: {', '.join(f'{r:,.0f}' for r in double)}); "
            f"ratio to one: {statistics.median(double) / statistics.median(single):.2f}"
        )
    lines += [
        f"- {args.steps:,} steps per repeat, {args.repeats} repeats; episodes reset as they end.",
        "",
        f"## Scripted reference agent, {args.episodes} episodes (seeds 1000+), default scenario",
        "",
        table(scripted),
        "",
        f"## Uniform random agent, {args.episodes} episodes (seeds 1000+)",
        "",
        table(random),
        "",
        "`steps` is the episode length (1000 = survived to the time limit); `died` is 1 when health reached 0.",
        "",
        "## Views",
        "",
        "- `agent_view.png`: the agent's observation (84x84 grayscale) six steps after the start, enlarged 4x.",
        "- `human_view.png`: the same moment at 640x480 in colour with the HUD, for humans.",
        "- `human_corridor.png`: looking north along the agent's acid corridor (items at its end).",
        "",
    ]
    (args.out / "README.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
