"""Reward schemes: fixed and dynamic weights, the elitist buffer, and the learned weight net."""

import numpy as np
import pytest
import torch
from conftest import flat, one_line_error, oprl
from gymnasium import spaces

from oprl_cli.balance import Trajectory, make_scheme
from oprl_cli.balance.buffer import TrajectoryBuffer
from oprl_cli.balance.preference import preference_loss
from oprl_cli.config import ConfigError, OPRLConfig, SchemeConfig
from oprl_cli.env_info import EnvInfo
from oprl_cli.learners.networks import set_layout

DELIVERY = EnvInfo(
    spaces.Box(np.array([0, 0, -1, 0], np.float32), np.array([24, 20, 24, 100], np.float32)),
    spaces.Discrete(4),
    2,
    ("deliveries", "charges"),
    ("cell", "battery", "package", "charges"),
)


def obs_with_battery(*levels):
    return torch.tensor([[0.0, b, 9.0, 0.0] for b in levels])


def test_main_only_and_fixed_weights_scalarize():
    rewards = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    obs, actions = obs_with_battery(5, 5, 5), torch.zeros(3, dtype=torch.long)
    main = make_scheme(SchemeConfig(name="main"), DELIVERY, np.random.default_rng(0))
    assert main.scalarize(obs, actions, rewards).tolist() == [1.0, 0.0, 1.0]
    fixed = make_scheme(SchemeConfig(name="fixed", weights=(0.7, 0.3)), DELIVERY, np.random.default_rng(0))
    assert fixed.scalarize(obs, actions, rewards).tolist() == pytest.approx([0.7, 0.3, 1.0])


def test_eq10_switches_on_the_battery_threshold():
    scheme = make_scheme(SchemeConfig(name="dynamic", delta=9), DELIVERY, np.random.default_rng(0))
    w = scheme.weights(obs_with_battery(12, 9, 8, 0), torch.zeros(4, dtype=torch.long))
    assert w.tolist() == [[1, -1], [1, -1], [-1, 1], [-1, 1]]  # battery >= delta: deliver, else charge
    r = scheme.scalarize(
        obs_with_battery(12, 3), torch.zeros(2, dtype=torch.long), torch.tensor([[0.0, 1.0], [0.0, 1.0]])
    )
    assert r.tolist() == [-1.0, 1.0]  # charging is punished at high battery, rewarded at low


def traj(main: float, aux: float, length: int = 10, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    rewards = np.zeros((length, 2), np.float32)
    rewards[: int(main), 0] = 1
    rewards[length - int(aux) :, 1] = 1
    obs = rng.uniform(0, 20, size=(length, 4)).astype(np.float32)
    return Trajectory(obs, rng.integers(0, 4, size=length), rewards)


def test_buffer_retains_the_best_k_under_op_pareto():
    buf = TrajectoryBuffer(capacity=6)
    for main, aux in [(1, 0), (4, 0), (2, 5), (4, 1), (0, 9), (3, 3)]:
        buf.add(traj(main, aux))
    assert buf.full
    buf.retain(3)
    assert sorted(r.tolist() for r in buf.returns) == [[3, 3], [4, 0], [4, 1]]
    # only rewarding transitions are kept; return vectors are exact
    assert all(len(rows[0]) == int(np.count_nonzero(np.any(rows[2] != 0, axis=1))) for rows in buf.rows)


def test_weight_net_outputs_a_simplex_and_learns_a_planted_ordering():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = OPRLConfig(capacity=120, retain=60, weight_updates=400, pair_batch=64, learning_rate=3e-3)
    scheme = make_scheme(SchemeConfig(name="oprl", oprl=cfg), DELIVERY, rng)
    for i in range(cfg.capacity):
        main, aux = rng.integers(0, 6), rng.integers(0, 6)
        scheme.observe_episode(traj(main, aux, length=12, seed=i))
    assert scheme.ready()
    w = scheme.weights(obs_with_battery(1, 19), torch.tensor([0, 3]))
    assert torch.all(w >= 0) and torch.allclose(w.sum(-1), torch.ones(2))
    metrics = scheme.update()
    assert metrics["balancer/pair_accuracy"] >= 0.95
    assert len(scheme.buffer) == cfg.retain and not scheme.ready()


def test_a_logit_bound_keeps_every_gap_below_twice_the_bound():
    """`scheme.oprl.logit_bound` b: the same planted fit whose unbounded gaps exceed 2b stays below 2b,
    with the ordering still learned; an initial main weight is taken through the bound exactly."""

    def fitted(bound: float) -> dict[str, float]:
        torch.manual_seed(0)
        rng = np.random.default_rng(0)
        cfg = OPRLConfig(capacity=120, retain=60, weight_updates=400, learning_rate=3e-3, logit_bound=bound)
        scheme = make_scheme(SchemeConfig(name="oprl", oprl=cfg), DELIVERY, rng)
        for i in range(cfg.capacity):
            scheme.observe_episode(traj(rng.integers(0, 6), rng.integers(0, 6), length=12, seed=i))
        return scheme.update()

    free, bounded = fitted(0.0), fitted(2.0)
    assert free["balancer/logit_gap_max"] > 4.0 > bounded["balancer/logit_gap_max"], (free, bounded)
    assert bounded["balancer/pair_accuracy"] >= 0.95
    cfg = OPRLConfig(initial_main_weight=0.9, logit_bound=4.0)
    scheme = make_scheme(SchemeConfig(name="oprl", oprl=cfg), DELIVERY, np.random.default_rng(0))
    w = scheme.weights(obs_with_battery(1, 19), torch.tensor([0, 3]))
    assert torch.allclose(w[:, 0], torch.tensor([0.9, 0.9]))
    # a start the bound cannot reach is refused before any run starts (registry.check_config)
    from oprl_cli.config import RunConfig
    from oprl_cli.registry import check_config

    unreachable = SchemeConfig(name="oprl", oprl=OPRLConfig(initial_main_weight=0.999, logit_bound=3.0))
    with pytest.raises(ConfigError, match="initial_main_weight: 0.999 needs a logit of 6.91, beyond"):
        check_config(RunConfig(scheme=unreachable))


DOOM = EnvInfo(
    spaces.Dict(
        {
            "screen": spaces.Box(0, 255, (1, 36, 36), np.uint8),
            "features": spaces.Box(0, 40, (5,), np.float32),
        }
    ),
    spaces.Discrete(11),
    3,
    ("kills", "clips", "medkits"),
    ("health", "ammo", "kills", "clips", "medkits"),
)


def doom_obs(*health_ammo):
    features = torch.tensor([[h, c, 0.0, 0.0, 0.0] for h, c in health_ammo])
    return {"screen": torch.zeros(len(health_ammo), 1, 36, 36, dtype=torch.uint8), "features": features}


def test_eq11_switches_on_health():
    scheme = make_scheme(SchemeConfig(name="dynamic", rule="eq11", delta=10), DOOM, np.random.default_rng(0))
    w = scheme.weights(doom_obs((11, 0), (10, 5)), torch.zeros(2, dtype=torch.long))
    assert w.tolist() == [[1, 1, -1], [-1, -1, 1]]  # h > delta fights; otherwise heals


def test_eq12_by_hand():
    scheme = make_scheme(SchemeConfig(name="dynamic", rule="eq12", delta=10, m=3), DOOM, np.random.default_rng(0))
    w = scheme.weights(doom_obs((30, 1), (4, 2)), torch.zeros(2, dtype=torch.long))
    assert w.flatten().tolist() == pytest.approx([3, 2 / 2, -1, -3, -1, 10 / 5])


def test_oprl_weight_net_on_screens_scalarizes_only_rewarding_rows():
    scheme = make_scheme(SchemeConfig(name="oprl"), DOOM, np.random.default_rng(0))
    obs = doom_obs((20, 5), (20, 5), (20, 5))
    rewards = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    r = scheme.scalarize(obs, torch.tensor([0, 3, 4]), rewards)
    w = scheme.weights(obs, torch.tensor([0, 3, 4])).detach()
    assert torch.allclose(w.sum(-1), torch.ones(3))
    assert r.tolist() == pytest.approx([0.0, float(w[1, 0]), float(w[2, 2])])


def _screen_trajectories(n: int, rng: np.random.Generator) -> list[Trajectory]:
    """`n` short random trajectories of DOOM's spaces: random screens, features, actions and 0/1 rewards."""
    out = []
    for _ in range(n):
        steps = int(rng.integers(2, 5))
        obs = {
            "screen": rng.integers(0, 256, (steps, 1, 36, 36), dtype=np.uint8),
            "features": rng.uniform(0, 40, (steps, 5)).astype(np.float32),
        }
        out.append(Trajectory(obs, rng.integers(0, 11, steps), rng.integers(0, 2, (steps, 3)).astype(np.float32)))
    return out


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_a_channels_last_weight_net_computes_eq9_and_its_gradient_as_the_contiguous_one_does(optimizer):
    """`channels_last` changes the conv weights' memory order, not eq. (9): from the same init both layouts
    give the same loss and gradient on the buffer's pairs, to rounding, and a WeightUpdate with either
    optimiser runs on the channels-last net and lowers the loss (torch's L-BFGS flattens grads by view,
    which a channels-last grad refuses). Whole fits are compared only with Adam: an L-BFGS line search
    can take another path from a rounding difference."""
    cfg = OPRLConfig(capacity=6, retain=3, weight_updates=15, pair_batch=8, optimizer=optimizer, logit_bound=4.0)
    trajectories = _screen_trajectories(6, np.random.default_rng(0))
    grads, ends = {}, {}
    for layout in (True, False):
        torch.manual_seed(0)
        scheme = make_scheme(SchemeConfig(name="oprl", oprl=cfg), DOOM, np.random.default_rng(0))
        net = scheme.modules()[0]
        set_layout(net, layout)
        for trajectory in trajectories:
            scheme.observe_episode(trajectory)
        packed, pairs = scheme.buffer.pack(), scheme.buffer.ordered_pairs()
        learned = scheme.learned_returns(packed, np.arange(len(trajectories)))
        start = preference_loss(learned[pairs[:, 0]], learned[pairs[:, 1]])
        start.backward()
        grads[layout] = torch.cat([p.grad.flatten() for p in net.parameters()]), start.item()
        metrics = scheme.update()
        ends[layout] = metrics["balancer/loss_end"]
        assert metrics["balancer/loss_end"] < start.item()
        wanted = torch.channels_last if layout else torch.contiguous_format
        assert all(p.is_contiguous(memory_format=wanted) for p in net.parameters() if p.dim() == 4)
    assert grads[True][1] == pytest.approx(grads[False][1], rel=1e-6)
    torch.testing.assert_close(grads[True][0], grads[False][0], rtol=1e-4, atol=1e-7)
    if optimizer == "adam":
        assert ends[True] == pytest.approx(ends[False], rel=1e-4)


def _scripted_episode(env, charge_below: int, farm_after: int, rng, eps: float = 0.1) -> Trajectory:
    """Charging & delivery played by a scripted policy: to the next package, to the station once the
    battery is at most `charge_below`, and from `farm_after` deliveries on, to the station to bump its
    corner for ever (a charge at full battery each step); random moves with probability `eps`."""
    env.reset(seed=0)
    obs, actions, rewards, done = [], [], [], False
    while not done:
        s = env.unwrapped._state
        farming = s.package >= farm_after or s.battery <= charge_below
        row, col = env.unwrapped.station if farming else env.unwrapped.packages[s.package]
        if (s.row, s.col) != (row, col):
            action = (0 if row < s.row else 1) if s.row != row else (2 if col < s.col else 3)
        else:
            action = 0 if s.row == 0 else 3  # into the wall: stay (the station is the corner (0, 4))
        if rng.random() < eps:
            action = int(rng.integers(4))
        obs.append(env.unwrapped.observe(s))
        _, reward, terminated, truncated, _ = env.step(action)
        actions.append(action)
        rewards.append(reward)
        done = terminated or truncated
    return Trajectory(np.stack(obs), np.asarray(actions), np.stack(rewards).astype(np.float32))


@pytest.mark.parametrize("seed", [0, 1])
def test_the_balancer_alone_recovers_charging_at_low_battery_from_scripted_trajectories(seed):
    """A planted buffer with a known answer, apart from the RL loop: trajectories of scripted policies that
    charge below a battery threshold (more deliveries) or farm charges at full battery (fewer). OP-Pareto
    ranks the farmers low, so one WeightUpdate must weight a charge at low battery well above a charge at
    full battery (the paper's Table II pattern), deliveries near 1, with bounded logit gaps."""
    from envs.delivery import ChargingDeliveryEnv
    from oprl_cli.env_info import env_info

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = ChargingDeliveryEnv()
    info = env_info(env)
    assert info.state_feature == "battery"
    # 400 fitting steps: at the default 200 the fit on this buffer has not yet separated the batteries
    # (seed 0: w_c 0.05 at battery 0-5 after 200 steps, 0.93 after 400)
    oprl = OPRLConfig(capacity=60, retain=10, weight_updates=400)
    scheme = make_scheme(SchemeConfig(name="oprl", oprl=oprl), info, rng)
    episodes = []
    for _ in range(60):
        charge_below, farm_after = int(rng.choice([2, 4, 6, 8, 10])), int(rng.choice([0, 1, 2, 4, 8, 99, 99, 99]))
        episodes.append(_scripted_episode(env, charge_below, farm_after, rng))
        scheme.observe_episode(episodes[-1])
    assert not scheme.policy_may_learn()  # Algorithm 1: no PolicyUpdate before the first WeightUpdate
    metrics = scheme.update()
    assert scheme.policy_may_learn()

    def weights_where(objective: int) -> tuple[np.ndarray, np.ndarray]:
        rows = [(t.obs[t.rewards[:, objective] > 0], t.actions[t.rewards[:, objective] > 0]) for t in episodes]
        obs, actions = np.concatenate([o for o, _ in rows]), np.concatenate([a for _, a in rows])
        with torch.no_grad():
            return obs[:, 1], scheme.weights(torch.from_numpy(obs), torch.from_numpy(actions)).numpy()

    battery, w = weights_where(1)
    low, full = w[battery <= 9, 1].mean(), w[battery >= 19, 1].mean()
    assert low >= 0.3 and full <= 0.1 and low >= 5 * full, (low, full)
    assert weights_where(0)[1][:, 0].mean() >= 0.9
    assert metrics["balancer/logit_gap_max"] < 8 and metrics["balancer/pair_accuracy"] > 0.95
    # the diagnostics name the clauses and the weights by battery bin
    assert metrics["balancer/pairs_absolute"] > metrics["balancer/pairs_pareto_only"] > 0
    assert metrics["balancer/w_charges/battery_0-5"] > metrics["balancer/w_charges/battery_15-20"]


def _rows(*cells: tuple[float, float, float]) -> Trajectory:
    """A trajectory of rewarding rows only: (battery, delivered, charged) per row."""
    obs = np.array([[0.0, battery, 9.0, 0.0] for battery, _, _ in cells], np.float32)
    rewards = np.array([[d, c] for _, d, c in cells], np.float32)
    return Trajectory(obs, np.zeros(len(cells), np.int64), rewards)


# Every trajectory delivers at battery 12 and charges once at battery 3 (the charge it needs); TIED ones
# deliver as many and add a surplus charge at full battery; DIED ones deliver less and never charge.
NEEDED = [(12.0, 1, 0), (12.0, 1, 0), (3.0, 0, 1)]
TIED = [*NEEDED, (19.0, 0, 1)]
DIED = [(12.0, 1, 0)]


def test_contrasts_count_what_the_better_trajectory_collects_per_clause_and_bin():
    """Known answer: with 2 NEEDED, 1 TIED, 1 DIED trajectories the ordered pairs are TIED > NEEDED (x2,
    Pareto only) and NEEDED/TIED > DIED (x3, absolute); the contrast is the mean extra reward per bin."""
    from oprl_cli.balance import diagnostics

    buf = TrajectoryBuffer(4)
    for cells in (NEEDED, NEEDED, TIED, DIED):
        buf.add(_rows(*cells))
    packed = buf.pack()
    feature = diagnostics.state_feature("battery", DELIVERY.feature_names, DELIVERY.observation_space)
    out = diagnostics.contrasts(
        buf.return_matrix(), buf.ordered_pairs(), packed.rewards.numpy(), packed.offsets,
        packed.obs[:, 1].numpy(), feature, DELIVERY.objective_names,
    )  # fmt: skip
    assert out == {
        "balancer/contrast_deliveries/absolute/battery_10-15": 1.0,  # 2 deliveries against 1
        "balancer/contrast_charges/absolute/battery_0-5": 1.0,  # the needed charge, which DIED lacks
        "balancer/contrast_charges/absolute/battery_15-20": pytest.approx(1 / 3),  # TIED > DIED only
        "balancer/contrast_deliveries/pareto_only/battery_10-15": 0.0,
        "balancer/contrast_charges/pareto_only/battery_0-5": 0.0,  # cancels: both charge at battery 3
        "balancer/contrast_charges/pareto_only/battery_15-20": 1.0,  # the surplus charge
    }


@pytest.mark.parametrize("clauses", ["op-pareto", "absolute", "pareto-only"])
def test_clauses_choose_the_pairs_the_weight_net_fits(clauses):
    """On a buffer of NEEDED and TIED trajectories every ordered pair is Pareto-only: the one-clause
    setting "absolute" fits nothing (the net stays as initialised), the others learn to weight the surplus
    charge at full battery up — the Pareto clause rewards charges that cost no delivery."""
    torch.manual_seed(0)
    cfg = OPRLConfig(capacity=20, retain=10, weight_updates=100, clauses=clauses)
    scheme = make_scheme(SchemeConfig(name="oprl", oprl=cfg), DELIVERY, np.random.default_rng(0))
    for i in range(cfg.capacity):
        scheme.observe_episode(_rows(*(TIED if i % 2 else NEEDED)))
    full_battery = (obs_with_battery(19), torch.zeros(1, dtype=torch.long))
    before = scheme.weights(*full_battery)[0, 1].item()
    metrics = scheme.update()
    after = scheme.weights(*full_battery)[0, 1].item()
    assert metrics["balancer/pairs_pareto_only"] == 100 and metrics["balancer/pairs_absolute"] == 0
    if clauses == "absolute":
        assert "balancer/loss" not in metrics and after == pytest.approx(before)
    else:
        assert metrics["balancer/loss"] > 0 and after > 0.9 > before


def test_probe_refits_a_saved_buffer_under_each_clause(tmp_path):
    """`balance.probe`: a buffer saved from a checkpoint comes back whole, and refitting it under each
    clause fits that clause's pairs only; a file that is not a checkpoint is one ConfigError."""
    from oprl_cli.balance import probe

    buf = TrajectoryBuffer(8)
    for cells in (NEEDED, NEEDED, TIED, TIED, DIED, DIED):
        buf.add(_rows(*cells))
    torch.save({"format": 2, "env_steps": 1234, "scheme": {"buffer": buf.state_dict()}}, tmp_path / "ckpt.pt")
    assert probe.save_buffer(tmp_path / "ckpt.pt", tmp_path / "buffer.npz") == 1234
    back = probe.load_buffer(tmp_path / "buffer.npz")
    assert np.array_equal(back.return_matrix(), buf.return_matrix())
    assert all(
        np.array_equal(a, b) for ra, rb in zip(back.rows, buf.rows, strict=True) for a, b in zip(ra, rb, strict=True)
    )

    torch.manual_seed(0)
    table = probe.refit_by_clause(tmp_path / "buffer.npz", "delivery", seeds=1, cfg=OPRLConfig(weight_updates=100))
    fitted = dict(zip(table["clauses"], table["pairs fitted"], strict=True))
    assert fitted == {"op-pareto": 4 + 8, "absolute": 8, "pareto-only": 4}  # 2x2 TIED > NEEDED; 4x2 > DIED
    pareto_only = table.set_index("clauses").loc["pareto-only"]
    assert pareto_only["w_charges 15-20"] > 0.9

    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="bad.pt: not an OP-RL checkpoint"):
        probe.save_buffer(tmp_path / "bad.pt", tmp_path / "x.npz")
    with pytest.raises(ConfigError, match="x.npz: not a saved OP-RL buffer"):
        probe.load_buffer(tmp_path / "x.npz")

    # a Dict observation (Doom's screen + features) round-trips too, one array per entry
    doom = TrajectoryBuffer(4)
    for n in (2, 3):
        obs = {
            "screen": np.full((n, 1, 4, 4), n, np.uint8),
            "features": np.arange(n * 5, dtype=np.float32).reshape(n, 5),
        }
        doom.add(Trajectory(obs, np.arange(n, dtype=np.int64), np.eye(3, dtype=np.float32)[:n]))
    torch.save({"format": 2, "env_steps": 7, "scheme": {"buffer": doom.state_dict()}}, tmp_path / "doom.pt")
    assert probe.save_buffer(tmp_path / "doom.pt", tmp_path / "doom.npz") == 7
    for (oa, aa, ra), (ob, ab, rb) in zip(probe.load_buffer(tmp_path / "doom.npz").rows, doom.rows, strict=True):
        assert oa.keys() == ob.keys() and all(np.array_equal(oa[k], ob[k]) for k in oa)
        assert np.array_equal(aa, ab) and np.array_equal(ra, rb)

    # the command: a refit setting by --set, one clause setting by --only, the command line in the file
    out = tmp_path / "clauses.md"
    args = ("clauses", str(tmp_path / "buffer.npz"), "--seeds", "1", "--out", str(out))
    done = oprl(*args, "--set", "scheme.oprl.weight_updates=50", "--only", "pareto-only")
    assert done.returncode == 0, done.output
    text = out.read_text()
    assert "--env delivery --seeds 1 --set scheme.oprl.weight_updates=50 --only pareto-only`" in text
    assert "| pareto-only |" in text and "| op-pareto |" not in text and "| absolute |" not in text
    for bad, message in (
        (("--set", "dqn.learning_rate=1"), "--set dqn.learning_rate: a refit takes scheme.oprl.* settings only"),
        (("--set", "scheme.oprl.weight_updates=0"), "scheme.oprl.weight_updates"),
        (("--only", "both"), "--only both: not a clause setting; allowed: op-pareto, absolute, pareto-only"),
    ):
        assert message in flat(one_line_error(oprl(*args, *bad)))
