"""A2C (Sec. VI-C.1) through the one trainer: n-step returns, truncation bootstrap, determinism, and the
pinned env workers; learnability is in tests/slow/test_learnability.py."""

import os
import select
import signal

import numpy as np
import pytest
import torch
from conftest import EXPERIMENTS, tiny

from oprl_cli import vec_env
from oprl_cli.assemble import build
from oprl_cli.experiments import resolve
from oprl_cli.learners.a2c import n_step_returns
from oprl_cli.registry import make_env
from oprl_cli.stops import EnvWorkerDied
from oprl_cli.trainer import train
from oprl_cli.vec_env import ProcVecEnv, StepBatch, SyncVecEnv


def tiny_a2c(**overrides):
    return tiny(**{"learner": "a2c", "n_envs": 8, "a2c.n_steps": 5, "a2c.lstm_hidden": 32, **overrides})


def test_n_step_returns_by_hand():
    rewards = torch.tensor([[1.0], [0.0], [2.0]])
    dones = torch.tensor([[0.0], [1.0], [0.0]])
    returns = n_step_returns(rewards, dones, torch.tensor([5.0]), gamma=0.5)
    # t=2: 2 + 0.5*5 = 4.5; t=1 ends its episode: 0; t=0: 1 + 0.5*0 = 1
    assert returns[:, 0].tolist() == [1.0, 0.0, 4.5]
    # per-step factors (gamma^ticks): step 2 took 2 ticks, so its successor counts 0.25
    returns = n_step_returns(
        rewards, torch.zeros(3, 1), torch.tensor([8.0]), gamma=torch.tensor([[0.5], [0.5], [0.25]])
    )
    # t=2: 2 + 0.25*8 = 4; t=1: 0 + 0.5*4 = 2; t=0: 1 + 0.5*2 = 2
    assert returns[:, 0].tolist() == [2.0, 2.0, 4.0]


def test_truncation_bootstraps_from_the_true_final_observation():
    cfg = tiny_a2c(n_envs=2)
    learner = build(cfg)[2].learner  # the A2C inside its population of one (learners/base.py: SingleMember)
    venv = SyncVecEnv([lambda: make_env(cfg)] * 2)
    obs, _ = venv.reset(seed=0)
    learner.act(obs, 0)
    final = obs + 1.0
    step = StepBatch(
        obs,
        np.ones((2, 2), np.float32),
        np.array([False, True]),
        np.array([True, False]),
        final,
        np.ones(2, np.float32),
    )
    learner.observe(obs, np.zeros(2, np.int64), step)
    with torch.no_grad():
        state = (learner.state[0][:, :1], learner.state[1][:, :1])
        _, expected, _ = learner.net.step(torch.from_numpy(final[:1]), state, torch.zeros(1))
    values = learner.storage.truncation_values[0]
    assert values[0] == pytest.approx(float(expected[0]))  # truncated: V(final obs)
    assert values[1] == 0.0  # terminated: no bootstrap
    assert learner.starts.tolist() == [1.0, 1.0]  # both LSTM states restart
    batch_rewards = learner.storage.rewards[0]
    assert batch_rewards.tolist() == [[1.0, 1.0], [1.0, 1.0]]  # reward VECTORS are stored
    venv.close()


def test_a2c_same_seed_same_result():
    a, b = train(tiny_a2c(seed=3, total_steps=800)), train(tiny_a2c(seed=3, total_steps=800))
    for va, vb in zip(
        a.learner.learner.net.state_dict().values(), b.learner.learner.net.state_dict().values(), strict=True
    ):
        assert torch.equal(va, vb)
    assert a.evaluation.trace.equals(b.evaluation.trace)


def _rollout(venv, seed, steps, n):
    obs, _ = venv.reset(seed=seed)
    rng = np.random.default_rng(0)
    out = [obs]
    for _ in range(steps):
        s = venv.step(rng.integers(0, 4 if isinstance(obs, np.ndarray) else 11, size=n))
        out.append((s.obs, s.rewards, s.terminated, s.truncated, s.final_obs))
    venv.close()
    return out


def _equal(a, b):
    if isinstance(a, dict):
        return all(np.array_equal(a[k], b[k]) for k in a)
    if isinstance(a, tuple):
        return all(_equal(x, y) for x, y in zip(a, b, strict=True))
    return np.array_equal(a, b)


@pytest.mark.parametrize("env", ["delivery", "doom"])
def test_worker_processes_give_the_same_steps_as_one_process(env):
    if env == "delivery":
        cfg = tiny(n_envs=5, env_workers=2)
    else:
        cfg = resolve("doom", "quick", {"n_envs": 4, "env_workers": 2}, EXPERIMENTS)
    steps = 60 if env == "delivery" else 150
    sync = _rollout(SyncVecEnv([lambda: make_env(cfg)] * cfg.n_envs), 7, steps, cfg.n_envs)
    procs = _rollout(ProcVecEnv(cfg, cfg.n_envs, 2), 7, steps, cfg.n_envs)
    assert all(_equal(x, y) for x, y in zip(sync, procs, strict=True))
    ended = sum(int(s[2].sum() + s[3].sum()) for s in sync[1:])
    assert ended > 0  # autoreset and final_obs were exercised


def test_a_dead_or_failing_env_worker_raises_env_worker_died_and_its_group_is_reaped():
    cfg = tiny(n_envs=4, env_workers=2)
    venv = ProcVecEnv(cfg, cfg.n_envs, 2)
    venv.reset(seed=0)
    first, second = venv.procs
    assert os.getpgid(first.pid) == first.pid  # each worker leads its own group (its engines join it)
    os.kill(first.pid, signal.SIGKILL)
    with pytest.raises(EnvWorkerDied, match=rf"env worker 0 \(pid {first.pid}\) was killed by SIGKILL"):
        venv.step(np.zeros(4, np.int64))
    venv.close()
    assert not first.is_alive() and not second.is_alive()
    # an env that raises: the worker's reply is the error, in one line, and the worker ends
    venv = ProcVecEnv(cfg, cfg.n_envs, 1)
    venv.reset(seed=0)
    with pytest.raises(EnvWorkerDied, match=r"^env worker 0 \(pid \d+\): \w+Error: [^\n]+$"):
        venv.step(np.full(4, 99))  # an action the game does not have
    venv.close()
    assert not venv.procs[0].is_alive()


def test_a_worker_hung_on_its_dead_engine_is_killed_and_raises_env_worker_died(monkeypatch):
    """An engine that ends while its worker gives no reply: the worker is taken for hung, killed with its
    group, and the step raises (planted: a step that blocks once its engine is gone)."""
    monkeypatch.setattr(vec_env, "ENGINE_GRACE_S", 0.5)  # read by the trainer's side, this process
    cfg = resolve("mo:planted_envs:HangsOnDeadEngine-v0", "quick", {"learner": "a2c", "n_envs": 2, "env_workers": 1})
    venv = ProcVecEnv(cfg, cfg.n_envs, 1)
    venv.reset(seed=0)
    venv.step(np.zeros(2, np.int64))  # a step with its engines alive
    (worker,) = venv.procs
    engines = sorted(vec_env._children(worker.pid))
    assert len(engines) == 2  # one an env
    ended = os.pidfd_open(engines[0])
    os.kill(engines[0], signal.SIGKILL)
    assert select.select([ended], [], [], 30)[0]  # it has ended: a step sent before may still succeed
    os.close(ended)
    message = rf"^env worker 0 \(pid {worker.pid}\): its engine process {engines[0]} ended and the worker gave no "
    with pytest.raises(EnvWorkerDied, match=message + r"reply in 0.5 s \(killed\)$"):
        venv.step(np.zeros(2, np.int64))
    venv.close()
    assert not worker.is_alive() and worker.exitcode == -signal.SIGKILL


@pytest.mark.xdist_group("doom")
def test_channels_last_lays_out_the_convolutions_and_computes_what_the_contiguous_nets_do():
    """`channels_last` (operational: the same config hash) puts the A2C net's and the weight net's conv
    weights in channels-last memory, from the same initial values; both nets' outputs agree to rounding."""
    built = {}
    for layout in (True, False):
        cfg = resolve("doom", "quick", {"scheme.name": "oprl", "channels_last": layout}, EXPERIMENTS)
        _, scheme, learner = build(cfg)
        built[layout] = cfg, learner.learner.net, scheme.modules()[0]
    assert built[True][0].config_hash == built[False][0].config_hash
    for layout, (_, *nets) in built.items():
        convs = [p for net in nets for p in net.parameters() if p.dim() == 4]
        assert len(convs) == 4  # 2 conv layers in each of the 2 nets
        wanted = torch.channels_last if layout else torch.contiguous_format
        assert all(p.is_contiguous(memory_format=wanted) for p in convs)
        # (a 1-channel first layer's weight is in both layouts at once; the second layers' 16 are not)
        assert sum(p.is_contiguous() for p in convs) == (2 if layout else 4)
    rng = np.random.default_rng(0)
    obs = {
        "screen": torch.from_numpy(rng.integers(0, 256, (6, 1, 84, 84), dtype=np.uint8)),
        "features": torch.from_numpy(rng.random((6, 5), dtype=np.float32)),
    }
    actions, starts = torch.arange(6) % 3, torch.zeros(6)
    with torch.no_grad():
        (_, fast, fast_w), (_, slow, slow_w) = built[True], built[False]
        for a, b in zip(fast.state_dict().values(), slow.state_dict().values(), strict=True):
            assert torch.equal(a, b)  # the same init: the layout moves values, never changes them
        logits, values, _ = fast.step(obs, fast.initial_state(6), starts)
        logits_ref, values_ref, _ = slow.step(obs, slow.initial_state(6), starts)
        torch.testing.assert_close(logits, logits_ref, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(values, values_ref, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(fast_w(obs, actions), slow_w(obs, actions), rtol=1e-5, atol=1e-6)


def test_double_buffered_sampling_trains_the_same_run_as_the_serial_loop(monkeypatch):
    """`double_buffer` (operational): the policy acting on one env worker's envs while the other's step
    draws the same actions as acting on all envs at once, so the episodes are the same; the net is the
    same to rounding (a forward pass on 2 envs may round otherwise than one on 4)."""
    parts = []
    act_and_step = ProcVecEnv.act_and_step

    def counted(self, act):
        parts.append(len(self.remotes))
        return act_and_step(self, act)

    monkeypatch.setattr(ProcVecEnv, "act_and_step", counted)
    runs, logged = {}, {}
    for double in (True, False):
        cfg = tiny_a2c(n_envs=4, env_workers=2, total_steps=800, double_buffer=double)
        logged[double] = []
        runs[double] = train(cfg, log=lambda metrics, step, out=logged[double]: out.append((step, metrics)))
    assert parts == [2] * 200  # the double-buffered run's 800 env steps / 4 envs, by 2 workers; the other's none
    assert runs[True].episodes == runs[False].episodes > 0  # episodes ended: autoreset, final obs
    episodes = [[(s, m) for s, m in logged[d] if "rollout/ep_len" in m] for d in (True, False)]
    assert episodes[0] == episodes[1]  # every episode's length and return vector, at the same env step
    nets = [runs[d].learner.learner.net.state_dict() for d in (True, False)]
    for a, b in zip(nets[0].values(), nets[1].values(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
