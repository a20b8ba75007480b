"""Population training: P members in THE trainer loop, each the run it would be alone."""

import numpy as np
import pytest
import torch
from conftest import tiny

from oprl_cli.assemble import population_key
from oprl_cli.registry import make_env
from oprl_cli.trainer import MemberSpec, train, train_population
from oprl_cli.vec_env import StepBatch

OPRL_SMALL = {"scheme.oprl.capacity": 20, "scheme.oprl.retain": 10, "scheme.oprl.weight_updates": 20}


def histories(cfgs):
    """Train `cfgs` as one population; per member: {metric: [(step, value), ...]} and the result."""
    logs = [dict() for _ in cfgs]

    def logger(store):
        def log(metrics, step):
            for key, value in metrics.items():
                if not key.startswith("perf/"):  # wall-clock shares differ run to run
                    store.setdefault(key, []).append((step, value))

        return log

    results = train_population([MemberSpec(cfg, logger(logs[i])) for i, cfg in enumerate(cfgs)])
    return logs, results


def members():
    """Three members that differ in seed, scheme and gamma (OP-RL with a WeightUpdate every 10 episodes)."""
    return [
        tiny(seed=0, total_steps=2300),
        tiny(seed=1, total_steps=2300, **{"scheme.name": "fixed", "scheme.weights": [0.7, 0.3]}, gamma=0.9),
        tiny(seed=2, total_steps=2300, **{"scheme.name": "oprl", **OPRL_SMALL}),
    ]


def assert_close(a, b):
    assert a.keys() == b.keys()
    for key in a:
        steps_a, values_a = zip(*a[key], strict=True)
        steps_b, values_b = zip(*b[key], strict=True)
        assert steps_a == steps_b, key
        np.testing.assert_allclose(values_a, values_b, rtol=1e-5, atol=1e-6, err_msg=key)


def test_a_population_of_one_is_the_single_run_trainer():
    cfg = tiny(seed=5)
    (log,), (result,) = histories([cfg])
    alone = train(cfg)
    assert log["train/loss"] and result.evaluation.trace.equals(alone.evaluation.trace)
    for key, value in alone.learner.q.state_dict().items():
        assert torch.equal(value, result.learner.q.state_dict()[key])


def test_each_member_of_a_population_matches_the_member_trained_alone():
    """2,000 updates (learning from step 300 to 2,300) of each member, in a population of 3 and alone."""
    cfgs = members()
    together, results = histories(cfgs)
    assert all(not isinstance(r, BaseException) for r in results)
    assert any(k.startswith("balancer/") for k in together[2]), "the OP-RL member never balanced"
    for i, cfg in enumerate(cfgs):
        (alone,), (single,) = histories([cfg])
        assert len(alone["train/loss"]) >= 3
        assert_close(together[i], alone)
        for key, value in single.policy_state().items():
            torch.testing.assert_close(results[i].policy_state()[key], value, rtol=1e-5, atol=1e-6)


def test_members_never_share_data():
    """Changing one member's scheme and seed changes none of the other members' numbers."""
    cfgs = members()
    base, _ = histories(cfgs)
    planted = [
        cfgs[0],
        tiny(seed=9, total_steps=2300, **{"scheme.name": "fixed", "scheme.weights": [0.1, 0.9]}),
        cfgs[2],
    ]
    changed, _ = histories(planted)
    assert base[0] == changed[0] and base[2] == changed[2]
    assert base[1] != changed[1]


def test_a_failing_member_fails_alone():
    cfgs = [tiny(seed=0, total_steps=1500), tiny(seed=1, total_steps=1500, fail_at_step=700)]
    _, results = histories(cfgs)
    assert isinstance(results[1], RuntimeError) and "fail_at_step=700" in str(results[1])
    assert results[0].env_steps == 1500 and "eval/deliveries" in results[0].evaluation.metrics


def test_population_keys_group_what_can_share_stacked_networks():
    a, b = tiny(seed=0), tiny(seed=1, gamma=0.9, **{"scheme.name": "oprl"})
    assert population_key(a) == population_key(b) is not None
    assert population_key(tiny(**{"dqn.hidden": [32]})) != population_key(a)
    with pytest.raises(ValueError, match="dqn.hidden"):
        train_population([MemberSpec(a), MemberSpec(tiny(**{"dqn.hidden": [32]}))])


def test_stacked_q_gradients_land_in_flat_grad_bit_for_bit():
    """BatchedQ's layers are leaf views of `flat`; their gradients must be exactly those of slicing `flat`
    inside the graph, written into `flat.grad` (what Adam and the per-member clipping read), zeroed in
    place step after step, and Adam's in-place update must reach the layers the next forward uses."""
    from gymnasium import spaces

    from oprl_cli.learners.batched import BatchedQ, MemberAdam, stacked_mlp
    from oprl_cli.learners.networks import QNetwork

    torch.manual_seed(0)
    space = spaces.Box(np.zeros(4, np.float32), np.full(4, 20, np.float32))
    q = BatchedQ([QNetwork(space, 4, [100, 50]) for _ in range(5)])
    opt = MemberAdam([q.flat], torch.full((5,), 1e-2))
    x = torch.rand(5, 64, 4) * 20
    for _ in range(3):
        reference = q.flat.detach().clone().requires_grad_(True)
        (stacked_mlp((x - q.low) * q.scale, q.layers(reference)) ** 2).sum().backward()
        opt.zero_grad()
        (q(x) ** 2).sum().backward()
        assert q.flat.grad is not None and reference.grad is not None
        assert torch.equal(q.flat.grad, reference.grad) and q.flat.grad.abs().max() > 0
        before = q(x).detach()
        opt.step(torch.ones(5, dtype=torch.bool))
        assert not torch.equal(q(x).detach(), before)  # the leaves see the step


def test_stacked_q_is_each_members_own_qnetwork_and_adam_under_torch_adam():
    """Ground truth for the stacked network: each member's Q values, and after Adam steps its weights and
    Adam's moments, are what autograd and `torch.optim.Adam` give its own `QNetwork`; the moments a
    checkpoint holds are laid out as the weight blocks [in, out], then the biases."""
    from gymnasium import spaces

    from oprl_cli.learners.batched import BatchedQ, MemberAdam
    from oprl_cli.learners.networks import QNetwork

    torch.manual_seed(0)
    space = spaces.Box(np.zeros(4, np.float32), np.full(4, 20, np.float32))
    nets = [QNetwork(space, 4, [100, 50]) for _ in range(3)]
    q = BatchedQ(nets)
    opt = MemberAdam([q.flat], torch.full((3,), 1e-3))
    theirs = [torch.optim.Adam(n.parameters(), lr=1e-3) for n in nets]
    x, act = torch.rand(3, 64, 4) * 20, torch.randint(0, 4, (3, 64, 1))
    for _ in range(3):
        opt.zero_grad()
        ours = q(x)
        ours.gather(2, act).pow(2).mean(1).sum().backward()
        for m, net in enumerate(nets):
            theirs[m].zero_grad()
            alone = net(x[m])
            torch.testing.assert_close(ours[m].detach(), alone.detach(), rtol=1e-5, atol=1e-5)
            alone.gather(1, act[m]).pow(2).mean().backward()
            theirs[m].step()
        opt.step(torch.ones(3, dtype=torch.bool))
    for m, net in enumerate(nets):
        torch.testing.assert_close(q.member_state(m), net.state_dict(), rtol=1e-5, atol=1e-6)
        params = [p for name, p in net.named_parameters() if name.startswith("head.")]
        state = [theirs[m].state[p] for p in params[0::2] + params[1::2]]  # weights, then biases
        saved = opt.member_state(m)
        for key in ("exp_avg", "exp_avg_sq"):
            blocks = [s[key].t().reshape(-1) if s[key].dim() == 2 else s[key] for s in state]
            torch.testing.assert_close(saved[key][0], torch.cat(blocks), rtol=1e-4, atol=1e-9)


def test_the_one_env_fast_paths_give_the_general_paths_batches_and_rows():
    """Members on other envs than delivery step one env each; that vector-env step skips the general
    path's lists and must give exactly what that path gives. The replay stores the same rows whether a
    write carries one row or two (a population writes one per member and step)."""
    from oprl_cli.buffers import ReplayBuffer
    from oprl_cli.vec_env import make_vec_env

    cfg = tiny()
    fast, general = make_vec_env(cfg), make_vec_env(cfg)
    assert fast.num_envs == 1
    general.num_envs = 2  # any count but 1 takes the general path (it iterates over the envs themselves)
    transitions, obs, episodes = [], fast.reset(0)[0], 0
    general.reset(0)
    for a in np.random.default_rng(0).integers(0, 4, size=(400, 1)):
        step, other = fast.step(a), general.step(a)
        for field in ("obs", "rewards", "terminated", "truncated", "final_obs", "ticks"):
            x, y = getattr(step, field), getattr(other, field)
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), field
        episodes += int(step.terminated[0] or step.truncated[0])
        transitions.append((obs, a, step.rewards, step.final_obs, step.terminated, step.ticks))
        obs = step.obs
    assert episodes > 3  # autoresets crossed
    # the replay: one row per write against two rows per write
    one, two = ReplayBuffer(50, (4,), 2, 2), ReplayBuffer(50, (4,), 2, 2)
    for t in transitions:
        one.add(np.array([1]), *(x[None] for x in t))
    for first, second in zip(transitions[::2], transitions[1::2], strict=True):
        two.add(np.array([1]), *(np.concatenate([x, y])[None] for x, y in zip(first, second, strict=True)))
    assert np.array_equal(one.data, two.data) and np.array_equal(one.pos, two.pos)
    assert np.array_equal(one.size, two.size)


def test_member_adam_is_torch_adam_member_by_member():
    """The fused per-member Adam: each member's rows move as `torch.optim.Adam` moves that member alone,
    with its own learning rate and step count; a member outside `active` does not move at all."""
    from oprl_cli.learners.batched import MemberAdam

    gen = torch.Generator().manual_seed(0)
    start, lrs = torch.randn(3, 7, generator=gen), torch.tensor([1e-2, 1e-3, 1e-2])
    flat = torch.nn.Parameter(start.clone())
    flat.grad = torch.zeros_like(flat)
    ours = MemberAdam([flat], lrs)
    alone = [torch.nn.Parameter(start[m].clone()) for m in range(3)]
    theirs = [torch.optim.Adam([p], lr=float(lrs[m])) for m, p in enumerate(alone)]
    for t in range(6):
        grads = torch.randn(3, 7, generator=gen)
        active = torch.tensor([True, t % 2 == 0, t < 3])
        flat.grad.copy_(grads)
        ours.step(active)
        for m in range(3):
            if active[m]:
                alone[m].grad = grads[m].clone()
                theirs[m].step()
    for m in range(3):
        torch.testing.assert_close(flat.detach()[m], alone[m].detach(), rtol=1e-6, atol=1e-7)
        assert ours.member_state(m)["step"] == theirs[m].state[alone[m]]["step"].item()


def test_a_population_steps_its_delivery_envs_as_one_array_game_and_checkpoints_them_as_envs():
    """Delivery members share one DeliveryBatch; a member's snapshot is the pickled envs a SyncVecEnv
    snapshot holds, so a run checkpointed either way resumes either way."""
    from oprl_cli.population_envs import PopulationEnvs
    from oprl_cli.vec_env import SyncVecEnv

    cfgs = [tiny(seed=s) for s in range(3)]
    envs = PopulationEnvs(cfgs)
    assert len(envs.shared) == 1 and not envs.own
    alone = SyncVecEnv([lambda: make_env(cfgs[1])])
    assert np.array_equal(envs.reset(1, 0), alone.reset(seed=0)[0])
    for m in (0, 2):
        envs.reset(m, 0)
    rng = np.random.default_rng(0)
    for _ in range(60):
        actions = [rng.integers(0, 4, size=1) for _ in range(3)]
        mine, theirs = envs.step(actions, [0, 1, 2])[1], alone.step(actions[1])
        assert isinstance(mine, StepBatch)
        for a, b in zip(mine, theirs, strict=True):
            assert np.array_equal(a, b)
    restored = SyncVecEnv([lambda: make_env(cfgs[1])])
    assert restored.restore(envs.snapshot(1))
    again = PopulationEnvs(cfgs)
    assert again.restore(1, alone.snapshot())
    actions = [np.array([2])] * 3
    for a, b, c in zip(restored.step(actions[1]), again.step(actions, [1])[1], alone.step(actions[1]), strict=True):
        assert np.array_equal(a, b) and np.array_equal(b, c)
