"""`oprl bench` sections delivery and doom: env, trainer and learner throughput against their limits."""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from oprl_cli.bench_base import Figure, Sizes, delivery_cfg
from oprl_cli.bench_doom_fit import bench_doom_fit
from oprl_cli.bench_population import bench_doom_sweep


def _top_shares(shares: dict[str, float]) -> str:
    """The loop's four largest phases by share of its time, largest first: "env 41%, update 34%, ..."."""
    return ", ".join(f"{k} {v:.0%}" for k, v in sorted(shares.items(), key=lambda kv: -kv[1])[:4])


# -- charging & delivery -------------------------------------------------------------------------------------
def _random_steps_sps(venv, n_actions: int, vector_steps: int, seed: int) -> float:
    """Env steps/s of `venv` stepped with uniform random actions (no policy), timed after its reset; closes it."""
    try:
        venv.reset(seed=seed)
        actions = np.random.default_rng(seed).integers(n_actions, size=(vector_steps, venv.num_envs))
        start = time.perf_counter()
        for a in actions:
            venv.step(a)
        elapsed = time.perf_counter() - start
    finally:
        venv.close()
    return vector_steps * venv.num_envs / elapsed


def _raw_env_sps(cfg, steps: int, n_envs: int) -> float:
    from gymnasium import spaces

    from oprl_cli.registry import make_env
    from oprl_cli.vec_env import SyncVecEnv

    venv = SyncVecEnv([lambda: make_env(cfg)] * n_envs)
    space = venv.envs[0].action_space
    assert isinstance(space, spaces.Discrete)  # charging & delivery's moves
    return _random_steps_sps(venv, int(space.n), steps // n_envs, seed=0)


def _single_env_sps(cfg, steps: int) -> float:
    from envs import random_policy_rate
    from oprl_cli.registry import make_env

    return random_policy_rate(make_env(cfg), steps)


def _core_times(cores: list[int]) -> tuple[float, float] | None:
    """(busy, total) jiffies of `cores` so far, from /proc/stat (None where there is none: not Linux).
    Idle and iowait count as not busy; every process on the core counts, ours or not."""
    try:
        with open("/proc/stat") as f:
            lines = f.read().splitlines()
    except OSError:
        return None
    busy = total = 0.0
    wanted = {f"cpu{c}" for c in cores}
    for line in lines:
        name, *fields = line.split()
        if name in wanted:
            values = [float(v) for v in fields[:8]]  # user nice system idle iowait irq softirq steal
            total += sum(values)
            busy += sum(values) - values[3] - values[4]
    return busy, total


def _trainer_sps(cfg) -> tuple[float, dict[str, float]]:
    """Env steps/s of the training loop alone (no tracking; evaluation excluded) and its time shares, with
    `cores_busy`: the share of the usable cores' time that something ran during the loop (filling the idle
    time alone adds at most 1 / cores_busy; overlap can add more where it replaces waiting or spinning
    threads, which count as busy, with work)."""
    from oprl_cli.trainer import train

    shares: dict[str, list[float]] = {}
    cores = sorted(os.sched_getaffinity(0))
    marks: list[tuple[float, float] | None] = []
    balancer: list[float] = []  # OP-RL: the seconds of each WeightUpdate (balance/oprl.py)

    def log(metrics: dict[str, float], step: int) -> None:
        if not marks:  # the first log: the envs are up and the loop is running (engine start-up excluded)
            marks.append(_core_times(cores))
        for k, v in metrics.items():
            if k.startswith("perf/share_"):
                shares.setdefault(k.removeprefix("perf/share_"), []).append(v)
        if "perf/balancer_seconds" in metrics:
            balancer.append(metrics["perf/balancer_seconds"])

    result = train(cfg, log)
    out = {k: float(np.mean(v)) for k, v in shares.items()}
    if balancer:  # over the whole loop, not the mean of the log windows' shares (a window holds 0 or 1 of them)
        out["weight_updates"], out["balancer_wall_share"] = len(balancer), sum(balancer) / result.wall_seconds
    end = _core_times(cores)
    if marks and marks[0] is not None and end is not None and end[1] > marks[0][1]:
        out["cores_busy"] = (end[0] - marks[0][0]) / (end[1] - marks[0][1])
    return result.mean_sps, out


def _trainer_child(cfg, out) -> None:
    out.put(_trainer_sps(cfg))


def _trainer_sps_in_process(cfg, env: dict[str, str]) -> tuple[float, dict[str, float]]:
    """`_trainer_sps` in a fresh (spawned) process whose environment has `env` on top of this one's."""
    import multiprocessing as mp
    import queue

    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    saved = {key: os.environ.get(key) for key in env}
    os.environ.update(env)
    try:
        proc = ctx.Process(target=_trainer_child, args=(cfg, out))
        proc.start()
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key)
            else:
                os.environ[key] = value
    while True:
        try:
            result: tuple[float, dict[str, float]] = out.get(timeout=5)
        except queue.Empty:
            if not proc.is_alive():
                raise RuntimeError(f"the bench's trainer process exited with code {proc.exitcode}") from None
            continue
        proc.join()
        return result


def _vec_env_sps(cfg, vector_steps: int, n_actions: int) -> float:
    """Env steps/s of the run's vector env alone (its env workers, pipes and batching; uniform random
    actions, no policy): what the loop's env phase could reach if nothing else ran."""
    from oprl_cli.vec_env import make_vec_env

    return _random_steps_sps(make_vec_env(cfg), n_actions, vector_steps, cfg.seed)


def _learner_ceiling(cfg, repeats: int) -> tuple[float, float, float | None, float]:
    """(median seconds per learner update, env steps per update, for A2C the median seconds of the
    update's forward pass alone: the rollout's `sequence` without grad, and the median seconds of one
    `act` call on the run's `n_envs` observations) with a full replay / real rollout."""
    import torch

    from oprl_cli import obs as obs_util
    from oprl_cli.assemble import build
    from oprl_cli.learners.a2c import A2C
    from oprl_cli.learners.base import SingleMember
    from oprl_cli.vec_env import make_vec_env, stack_steps

    info, scheme, learner = build(cfg)
    venv = make_vec_env(cfg)
    obs, _ = venv.reset(seed=cfg.seed)
    steps = 0
    acts: list[float] = []

    def act(obs: Any, steps: int) -> Any:
        start = time.perf_counter()
        actions = learner.act([obs], [steps])[0]
        acts.append(time.perf_counter() - start)
        return actions

    # fill the learner's storage with real transitions until an update is due
    while True:
        actions = act(obs, steps)
        step = venv.step(actions)
        learner.observe([0], obs_util.stack_members([obs]), actions[None], stack_steps([step]))
        obs = step.obs
        before, steps = steps, steps + cfg.n_envs
        if learner.updates_due(0, before, steps) and (cfg.learner != "dqn" or steps >= 5_000):
            break
    times, forwards = [], []
    for _ in range(repeats):
        batch = learner.next_batch(0)
        if cfg.learner == "a2c":  # the same rollout's forward pass, before the update changes the net
            assert isinstance(learner, SingleMember) and isinstance(learner.learner, A2C)  # build: A2C runs alone
            start = time.perf_counter()
            with torch.no_grad():
                learner.learner.net.sequence(batch.obs, batch.initial_state, batch.starts)
            forwards.append(time.perf_counter() - start)
        start = time.perf_counter()
        learner.update({0: batch}, [scheme])
        times.append(time.perf_counter() - start)
        if cfg.learner == "a2c":  # a fresh rollout for the next timing
            while not learner.updates_due(0, 0, 0):
                actions = act(obs, steps)
                step = venv.step(actions)
                learner.observe([0], obs_util.stack_members([obs]), actions[None], stack_steps([step]))
                obs = step.obs
    venv.close()
    if cfg.learner == "a2c":
        per_update = cfg.a2c.n_steps * cfg.n_envs
    else:
        per_update = cfg.dqn.train_freq / cfg.dqn.gradient_steps
    forward = float(np.median(forwards)) if forwards else None
    return float(np.median(times)), float(per_update), forward, float(np.median(acts))


def bench_delivery(sizes: Sizes) -> list[Figure]:
    figures = []
    cfg = delivery_cfg(sizes, "main")
    single = [_single_env_sps(cfg, sizes.env_steps) for _ in range(sizes.repeats)]
    figures.append(Figure("delivery", "raw env, 1 env (random actions)", "env steps/s", single))
    vec = [_raw_env_sps(cfg, sizes.env_steps, 8) for _ in range(sizes.repeats)]
    figures.append(Figure("delivery", "raw env, SyncVecEnv of 8", "env steps/s", vec))
    seconds, per_update, _, _ = _learner_ceiling(cfg, sizes.update_repeats)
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
    schemes: dict[str, dict[str, Any]] = {
        "main": {},
        "fixed": {"scheme.weights": (0.7, 0.3)},
        "dynamic": {"scheme.delta": 9.0},
        "oprl": {},
    }
    for scheme, extra in schemes.items():
        runs = [_trainer_sps(delivery_cfg(sizes, scheme, **extra)) for _ in range(sizes.repeats)]
        sps = [r[0] for r in runs]
        shares = {k: round(float(np.mean([r[1].get(k, 0.0) for r in runs])), 3) for k in runs[0][1]}
        top = _top_shares(shares)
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
    from envs.doom.env import ACTIONS
    from envs.doom.report import parallel_steps_per_second
    from oprl_cli.experiments import resolve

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
    # the run's vector env alone (env workers, pipes, 8 engines a worker): the loop's env phase at best
    vec = [_vec_env_sps(default, sizes.doom_env_steps // default.n_envs, len(ACTIONS)) for _ in range(sizes.repeats)]
    figures.append(
        Figure(
            "doom",
            f"vector env alone ({default.n_envs} envs over {default.env_workers} env workers, random actions)",
            "env steps/s",
            vec,
            raw_name,
            raw_limit,
            "no policy: what pipes, batching and several engines a worker cost against one engine a core",
        )
    )
    # issue 8's cut: a second torch thread for the learner while the env workers wait (with OpenMP's idle
    # spin shortened, oprl_cli/__init__.py); one thread, the setting before the cut, is measured beside it
    # and the conv layout: the default channels-last against the contiguous one runs had before it; and
    # double-buffered sampling, a candidate not adopted, against the default serial loop (the trainer only:
    # the update is the same)
    variants = [(f"torch_threads={default.torch_threads}", default)]
    cuts: dict[str, tuple[str, Any, str]] = {
        "torch_threads=1": ("torch_threads", 1, "issue 8's cut"),
        "channels_last=false": ("channels_last", False, "the channels-last conv layout"),
        "double_buffer=true": ("double_buffer", True, "double-buffered sampling, not the default"),
    }
    for label, (key, value, _) in cuts.items():
        if getattr(default, key) != value:
            variants.append((label, resolve("doom", "quick", {**_doom_main(sizes), key: value})))
    # and libgomp's idle threads not spinning at all: how much of the loop's busy time is spinning (the
    # default run in a fresh process whose environment sets it: libgomp reads it once, when torch loads)
    spins = {"GOMP_SPINCOUNT=0": {"GOMP_SPINCOUNT": "0"}}
    cuts.update({label: ("", None, "idle OpenMP threads sleep at once") for label in spins})
    variants += [(label, default) for label in spins]
    ceilings, act_seconds = {}, {}
    for label, cfg in variants:
        if label == "double_buffer=true" or label in spins:  # the same update: the ceiling of the default
            continue
        seconds, per_update, forward, act_seconds[label] = _learner_ceiling(cfg, max(5, sizes.update_repeats // 5))
        ceilings[label] = per_update / seconds
        split = f", its forward pass {forward * 1000:.1f} ms ({forward / seconds:.0%})" if forward else ""
        figures.append(
            Figure(
                "doom",
                f"A2C learner ceiling, {label} (update alone x env steps per update)",
                "env steps/s",
                [ceilings[label]],
                notes=f"one update ({cfg.a2c.n_steps} steps x {cfg.n_envs} envs) {seconds * 1000:.1f} ms median"
                + split
                + f"; acting on {cfg.n_envs} envs {act_seconds[label] * 1000:.2f} ms median",
            )
        )
    core_limit = _core_limit(cores, float(np.median(one)), ceilings, act_seconds, default.n_envs)
    # interleaved (A, B, A, B, ...): a slower spell of this shared machine hits both settings alike
    runs: dict[str, list[tuple[float, dict[str, float]]]] = {label: [] for label, _ in variants}
    oprl_cfg = _doom_oprl(sizes)
    oprl_runs: list[tuple[float, dict[str, float]]] = []
    for _ in range(sizes.repeats):
        for label, cfg in variants:
            runs[label].append(_trainer_sps_in_process(cfg, spins[label]) if label in spins else _trainer_sps(cfg))
        oprl_runs.append(_trainer_sps(oprl_cfg))
    for label, cfg in variants:
        sps = [r[0] for r in runs[label]]
        busy = [r[1].pop("cores_busy") for r in runs[label] if "cores_busy" in r[1]]
        shares = {k: float(np.mean([r[1].get(k, 0.0) for r in runs[label]])) for k in runs[label][0][1]}
        top = _top_shares(shares)
        note = f"16 envs, {cfg.env_workers} env workers; loop time: {top}; target >= 1,500 env steps/s"
        figures.append(
            Figure("doom", f"A2C trainer (main), {label} / {raw_name}", "env steps/s", sps, raw_name, raw_limit, note)
        )
        if label in ceilings:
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
        if core_limit is not None and label == variants[0][0]:  # issue 36: the loop against what the cores allow
            limit, costs = core_limit
            figures.append(
                Figure(
                    "doom",
                    f"A2C trainer (main), {label} / {len(cores)}-core limit from single-core costs",
                    "env steps/s",
                    sps,
                    f"{len(cores)} cores / core time per env step",
                    limit,
                    f"core time per env step, each measured on one core above: {costs}; nothing waiting, "
                    "no contention; target >= 2,000 env steps/s and >= 0.75 of this limit",
                )
            )
        if busy:  # issue 36, item 2: what overlapping the loop's phases (env, act, update) could add at most
            top_busy = float(np.median(busy))
            figures.append(
                Figure(
                    "doom",
                    f"cores busy during the A2C trainer loop (main), {label}",
                    "share",
                    busy,
                    notes=f"{len(cores)} cores, /proc/stat; filling the idle time alone would give at most "
                    f"1 / busy = {1 / top_busy:.2f}x (~{np.median(sps) / top_busy:,.0f} env steps/s); busy time "
                    "includes threads waiting and spinning",
                )
            )
    default_label = variants[0][0]
    median = {label: float(np.median([r[0] for r in runs[label]])) for label, _ in variants}
    for other, _ in variants[1:]:
        # an earlier setting: the default's speed-up over it; a candidate: its own over the default
        num, den = (
            (default_label, other) if other in ("torch_threads=1", "channels_last=false") else (other, default_label)
        )
        figures.append(
            Figure(
                "doom",
                f"A2C trainer speed-up, {num} over {den} ({cuts[other][2]})",
                "ratio",
                [median[num] / median[den]],
                notes="medians of the interleaved runs above",
            )
        )
    figures += _oprl_figures(oprl_cfg, oprl_runs, median[default_label])
    return figures + bench_doom_sweep(sizes) + bench_doom_fit(sizes)


def _doom_oprl(sizes: Sizes) -> Any:
    """The `oprl` grid's run (Appendix C-B: M = 500, K = 150) with the policy learning from the first step
    (`policy_waits` off): its loop costs what a run's does after its first WeightUpdate, from the start."""
    from oprl_cli.experiments import resolve

    overrides = {"scheme.name": "oprl", "total_steps": sizes.doom_oprl_steps, "scheme.oprl.policy_waits": False}
    return resolve("doom", "quick", overrides)


def _oprl_figures(cfg: Any, runs: list[tuple[float, dict[str, float]]], main_sps: float) -> list[Figure]:
    """Issue 36, items 3-4: OP-RL's loop against main-only's (both measured in this bench, interleaved), and
    its WeightUpdates' share of the loop's wall time."""
    from oprl_cli.trainer import _Clock

    sps = [r[0] for r in runs]
    updates = [int(r[1].get("weight_updates", 0)) for r in runs]
    shares = {k: float(np.mean([r[1].get(k, 0.0) for r in runs])) for k in _Clock.PHASES}
    top = _top_shares(shares)
    figures = [
        Figure(
            "doom",
            f"A2C trainer (oprl, M {cfg.scheme.oprl.capacity}, K {cfg.scheme.oprl.retain}) / A2C trainer (main)",
            "env steps/s",
            sps,
            "A2C trainer (main), the default above",
            main_sps,
            f"{cfg.total_steps:,} env steps, the policy learning from the start; {min(updates)}-{max(updates)} "
            f"WeightUpdates a run; loop time (mean of the log windows): {top}; target >= 1,600 env steps/s",
        )
    ]
    if all(updates):
        figures.append(
            Figure(
                "doom",
                "OP-RL WeightUpdates' share of the loop's wall time (oprl trainer above)",
                "share",
                [r[1]["balancer_wall_share"] for r in runs],
                notes="the sum of a run's perf/balancer_seconds over its training wall time; target <= 0.15. The "
                "weight net's forward on each rollout runs in the update phase: the ratio above counts it",
            )
        )
    return figures


def _core_limit(
    cores: list[int], engine_sps: float, ceilings: dict[str, float], act_seconds: dict[str, float], n_envs: int
) -> tuple[float, str] | None:
    """What the usable cores could give if each env step's work ran on them back to back with no wait
    (issue 36): cores / (engine + update + acting), each one core's time per env step as measured on one
    core in this bench (the engine in its pinned process, the update and acting with 1 torch thread);
    None without a 1-thread measurement."""
    if "torch_threads=1" not in ceilings:
        return None
    parts = {
        "engine": 1 / engine_sps,
        "update": 1 / ceilings["torch_threads=1"],
        "act": act_seconds["torch_threads=1"] / n_envs,
    }
    costs = ", ".join(f"{name} {seconds * 1000:.3f} ms" for name, seconds in parts.items())
    return len(cores) / sum(parts.values()), costs


def _doom_main(sizes: Sizes) -> dict[str, Any]:
    return {"scheme.name": "main", "total_steps": sizes.doom_train_steps}
