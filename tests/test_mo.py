"""`--env mo:<gymnasium id>`: real MO-Gymnasium envs (deep-sea-treasure-v0, resource-gathering-v0) trained,
evaluated, tracked in a real MLflow store and tabulated at tiny budgets; the default grid; bad input."""

import gymnasium as gym
import mlflow
import numpy as np
import pytest
import torch
from conftest import DST, RG, one_line_error, oprl, oprl_process
from gymnasium import spaces

from oprl_cli.config import ConfigError
from oprl_cli.experiments import expand, resolve
from oprl_cli.learners.networks import BoxScaler, DictEncoder, ImageEncoder, obs_encoder


def test_default_grid_of_an_env_without_a_table():
    """main only with the gamma sweep, equal fixed weights and OP-RL, 3 seeds; DQN chosen for vector states."""
    children = expand(DST, "quick")
    settings = sorted({(grid, cfg.setting) for grid, cfg in children})
    assert settings == [("fixed", "w0.5-0.5"), ("main", "gamma0.9"), ("main", "gamma0.95"), ("main", "gamma0.99"),
                        ("oprl", "M100-K50")]  # fmt: skip
    assert len(children) == 15 and {cfg.seed for _, cfg in children} == {0, 1, 2}
    assert {cfg.learner for _, cfg in children} == {"dqn"}
    rg = expand(RG, "quick", only=["fixed"], overrides={"mo.main": "1"})
    assert rg[0][1].scheme.weights == pytest.approx((1 / 3,) * 3, abs=1e-5) and rg[0][1].mo.main == "1"


def test_resource_gathering_with_gold_as_main(store, tmp_path, mo_experiments):
    """--main 1 puts gold first; the run trains, evaluates, and its table goes to its own folder."""
    result = oprl(
        "train", "--env", RG, "--main", "1", "--scheme", "oprl", "--budget", "tiny",
        "--experiments", str(mo_experiments), "--tracking-uri", store
    )  # fmt: skip
    assert result.returncode == 0, result.output
    mlflow.set_tracking_uri(store)
    run = mlflow.search_runs(experiment_names=[f"oprl-{RG}"]).iloc[0]
    assert run["status"] == "FINISHED" and run["params.mo.main"] == "1" and run["params.learner"] == "dqn"
    assert {"metrics.eval/obj0", "metrics.eval/obj1", "metrics.eval/obj2", "metrics.rollout/obj1"} <= set(run.index)
    trace = mlflow.artifacts.load_text(f"runs:/{run['run_id']}/eval_trace.csv").splitlines()[0].split(",")
    assert [c for c in trace if c.startswith("w_")] == ["w_obj1", "w_obj0", "w_obj2"]  # main first

    out = tmp_path / "results"
    table = oprl(
        "table", "--env", RG, "--main", "1", "--budget", "tiny", "--out", str(out),
        "--experiments", str(mo_experiments), "--tracking-uri", store,
    )  # fmt: skip
    assert table.returncode == 0, table.output
    folder = out / "mo-resource-gathering-v0-main-1"
    assert "obj1 (main)" in (folder / "baselines.md").read_text()
    assert "missing run" in (folder / "README.md").read_text()  # only the OP-RL seed 0 run was trained


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--env", "mo:no-such-env-v0"], "error: env 'mo:no-such-env-v0': Environment `no-such-env` doesn't exist."),
        (["--env", RG, "--main", "gold"], "error: mo: main objective 'gold' is not one of obj0, obj1, obj2 (or an index 0..2)"),
        (["--env", RG, "--main", "3"], "error: mo: main objective index 3 is out of range 0..2 (obj0, obj1, obj2)"),
        (["--env", "delivery", "--main", "1"], "error: --main '1' is for mo:<gymnasium id> envs; delivery's main objective is fixed (objective 0)"),
        (["--env", "mo:CartPole-v1"], "error: env 'mo:CartPole-v1': CartPole-v1 is not a multi-objective env"),
        (["--env", "mo:mo-mountaincarcontinuous-v0"], "error: env 'mo:mo-mountaincarcontinuous-v0' has a Box action space"),
        (["--env", "mo:"], "error: unknown env 'mo:'; allowed: delivery, doom, mo:<gymnasium id>"),
    ],
)  # fmt: skip
def test_bad_mo_input_is_one_line(fresh_store, args, needle):
    assert one_line_error(oprl("train", *args, "--tracking-uri", fresh_store)).startswith(needle)


def test_mo_gymnasium_missing_names_the_extra(fresh_store, tmp_path):
    """A missing optional package: a process of its own (this one has MO-Gymnasium imported)."""
    shadow = tmp_path / "shadow" / "mo_gymnasium"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text(
        "raise ModuleNotFoundError(\"No module named 'mo_gymnasium'\", name='mo_gymnasium')\n"
    )
    result = oprl_process("train", "--env", DST, "--tracking-uri", fresh_store, env={"PYTHONPATH": str(shadow.parent)})
    assert one_line_error(result) == (
        f"error: env '{DST}' needs MO-Gymnasium, an optional extra: pip install -e '.[mo]' (or pip install mo-gymnasium)"
    )


# --- preprocessing chosen from the observation space ---------------------------------------------------------


def test_encoder_follows_the_observation_space():
    vec = spaces.Box(0, 10, (3,), np.int32)
    image = spaces.Box(0, 255, (24, 24, 3), np.uint8)  # channels last
    enc, dim = obs_encoder(vec)
    assert isinstance(enc, BoxScaler) and dim == 3
    enc, dim = obs_encoder(image)
    assert isinstance(enc, ImageEncoder) and enc.layout == "hwc"
    assert enc(torch.zeros(5, 24, 24, 3, dtype=torch.uint8)).shape == (5, dim)
    both = spaces.Dict({"pixels": spaces.Box(0, 1, (2, 30, 30), np.float32), "state": vec})
    enc, dim = obs_encoder(both)
    assert isinstance(enc, DictEncoder) and dim == 256 + 3
    out = enc({"pixels": torch.rand(4, 2, 30, 30), "state": torch.ones(4, 3, dtype=torch.int32)})
    assert out.shape == (4, dim)
    with pytest.raises(ValueError, match="too small for the 'small' CNN"):
        obs_encoder(spaces.Box(0, 255, (8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="no encoder for observation space Discrete"):
        obs_encoder(spaces.Discrete(4))


class ImageCollect(gym.Env):
    """A tiny vector-reward env with image observations (MO-Gymnasium conventions): a dot to reach (+1 on
    objective 0) on a 24x24 screen, -0.1 per step on objective 1."""

    def __init__(self):
        self.observation_space = spaces.Box(0, 255, (24, 24, 1), np.uint8)
        self.action_space = spaces.Discrete(4)
        self.reward_space = spaces.Box(np.array([0.0, -0.1]), np.array([1.0, -0.1]), dtype=np.float32)
        self.reward_dim = 2
        self.objective_names = ("goal", "time")

    def _obs(self):
        img = np.zeros((24, 24, 1), np.uint8)
        img[self.pos[0] * 4 : self.pos[0] * 4 + 4, self.pos[1] * 4 : self.pos[1] * 4 + 4] = 255
        return img

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = np.array([0, 0])
        return self._obs(), {}

    def step(self, action):
        self.pos = np.clip(self.pos + [(-1, 0), (1, 0), (0, -1), (0, 1)][int(action)], 0, 5)
        done = bool((self.pos == 5).all())
        return self._obs(), np.array([float(done), -0.1], np.float32), done, False, {}


def test_image_observations_pick_a2c_and_train(tmp_path):
    from oprl_cli.trainer import train

    gym.register("oprl-test/ImageCollect-v0", entry_point=ImageCollect, max_episode_steps=50)
    env = "mo:oprl-test/ImageCollect-v0"
    cfg = resolve(env, "quick", {"scheme.name": "oprl", "total_steps": 400, "scheme.oprl.capacity": 4,
                                 "scheme.oprl.retain": 2, "mo.main": "time"})  # fmt: skip
    assert (cfg.learner, cfg.n_envs) == ("a2c", 8)
    result = train(cfg)
    assert result.info.objective_names == ("time", "goal")  # declared names, main first
    assert result.env_steps == 400 and set(result.evaluation.metrics) >= {"eval/time", "eval/goal"}
    with pytest.raises(ConfigError, match="learner: dqn needs a flat vector observation"):
        resolve(env, "quick", {"learner": "dqn"})
