"""`oprl solve` (oprl_cli/solved.py): the rewards of the baselines and of OP-RL solved exactly on charging &
delivery. The DP itself is tested in test_delivery_dp.py; here, what is fed to it."""

from pathlib import Path

import numpy as np
import pytest
from conftest import one_line_error, oprl

from oprl_cli.balance import make_scheme
from oprl_cli.experiments import expand
from oprl_cli.registry import built_info
from oprl_cli.solved import baseline_rows, buffer_rows, fit_configs, scheme_weights

ROOT = Path(__file__).resolve().parent.parent
BUFFER = ROOT / "results/delivery/buffers/all-fixes-s1.npz"


def test_a_schemes_weights_reach_the_dp_as_the_scheme_gives_them():
    """eq. (10) with delta 7 through `scheme_weights`: (1, -1) at battery >= 7, (-1, 1) below, any action."""
    (_, cfg), *_ = expand("delivery", "paper", seeds=1, only=["dynamic:eq10-delta7"])
    weights = scheme_weights(make_scheme(cfg.scheme, built_info(cfg), np.random.default_rng(0)))
    obs = np.array([[0, 6, 3, 0], [0, 7, 3, 0]], dtype=np.float32)
    np.testing.assert_array_equal(weights(obs, np.array([0, 3])), [[-1.0, 1.0], [1.0, -1.0]])


def test_main_only_and_a_farming_mix_are_solved_at_their_own_gamma():
    """The hand-designed rewards solved as DQN learns them: main-only at gamma 0.9 is myopic (4 deliveries, the
    paper's "3"), fixed [0.5, 0.5] farms the station (1 delivery, 16 charges: what every DQN seed did)."""
    configs = expand("delivery", "paper", seeds=1, only=["main:gamma0.9", "fixed:w0.5-0.5"])
    rows = {row["reward"]: row for row in baseline_rows(configs, None)}
    assert rows["main gamma0.9"]["exact policy: deliveries"] == "4" and rows["main gamma0.9"]["gamma"] == 0.9
    assert (rows["fixed w0.5-0.5"]["exact policy: deliveries"], rows["fixed w0.5-0.5"]["exact policy: charges"]) == (
        "1",
        "16",
    )


def test_eq_9s_optimum_on_a_committed_buffer_asks_the_policy_to_farm():
    """results/delivery/solved.md's finding on seed 1's paper-budget buffer: the reward of eq. (9)'s convex
    optimum (w_charges 0.81-1.0 at battery >= 10) is maximised by charging at the station (1 delivery), whatever
    the weights the buffer leaves unpinned; one fresh net of the paper's fit is solved too, its gap logged."""
    fits = fit_configs(expand("delivery", "paper", seeds=1, only=["oprl"]))
    rows, weights = buffer_rows(BUFFER, fits, refit_seeds=1)
    assert [row["exact policy: deliveries"] for row in rows[:2]] == ["1", "1"]
    assert [row["exact policy: charges"] for row in rows[:2]] == ["16", "16"]
    assert rows[2]["reward"].startswith("oprl fit") and rows[2]["eq. (9) above its optimum, %"] != "—"
    assert weights["all-fixes-s1.npz: w_charges at battery_10-15"] == pytest.approx(1.0, abs=0.01)


def test_a_file_that_is_not_a_buffer_is_one_line(tmp_path):
    bad = tmp_path / "notes.npz"
    bad.write_text("not an array")
    assert str(bad) in one_line_error(oprl("solve", "--buffer", str(bad)))
    doom = ROOT / "results/doom/runs-medium.json.gz"
    assert "solves delivery only" in one_line_error(oprl("solve", "--archive", str(doom)))
