"""The Doom scenario's rules, checked on real headless ViZDoom episodes (issue 4)."""

from __future__ import annotations

import math
import os
import struct
import warnings
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401  (registers the ids)
from envs.doom.env import ACTION_NAMES, DoomDefendLineAcidEnv
from envs.doom.render import preview, save_png
from envs.doom.scenario import Scenario, build, generate
from envs.doom.scripted import ScriptedAgent, play, steer
from oprl_cli.config import TICKING_ENVS

# module fixtures: one worker builds them
pytestmark = pytest.mark.xdist_group("doom")

A = {name: i for i, name in enumerate(ACTION_NAMES)}
# An empty, harmless arena for the item rules: no monsters, no acid.
ARENA = Scenario(monsters=0, acid_damage=0)


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("doom-cache")


def make(cache: Path, scenario: Scenario | None = None, **kwargs) -> DoomDefendLineAcidEnv:
    return DoomDefendLineAcidEnv(scenario, privileged=True, cache_dir=cache, **kwargs)


@pytest.fixture(scope="module")
def arena(cache):
    env = make(cache, ARENA)
    yield env
    env.close()


def walk_path(env, goal, max_steps=200, near=12.0):
    """Walks the agent to `goal`; returns (tic, reward) of every step on the way."""
    path = []
    for _ in range(max_steps):
        view = env.engine_view()
        if math.dist(goal, (view.x, view.y)) < near:
            break
        _, reward, terminated, truncated, _ = env.step(steer(view, goal))
        path.append((env.engine_view().tic, reward))
        assert not (terminated or truncated)
    return path


def walk_to(env, goal):
    """Walks the agent to `goal`; returns the rewards summed on the way."""
    return sum((reward for _, reward in walk_path(env, goal)), np.zeros(3))


def step_n(env, action, n):
    total = np.zeros(3)
    for _ in range(n):
        _, reward, *_ = env.step(A[action])
        total += reward
    return total


# -- the generator ---------------------------------------------------------------------------------------
def test_same_settings_give_byte_identical_files_and_changes_regenerate(tmp_path):
    first = build(Scenario(), tmp_path)
    again = build(Scenario(), tmp_path)
    assert first == again
    assert generate(Scenario()) == generate(Scenario())
    changed = build(Scenario(acid_interval=64), tmp_path)
    assert changed.parent != first.parent
    assert b"damageinterval = 64" in (changed.parent / "defend_line_acid.wad").read_bytes()


def test_wad_is_a_pwad_with_the_text_lumps(tmp_path):
    data = (build(Scenario(), tmp_path).parent / "defend_line_acid.wad").read_bytes()
    magic, count, directory = struct.unpack_from("<4sii", data)
    assert magic == b"PWAD"
    names = []
    for i in range(count):
        offset, size, name = struct.unpack_from("<ii8s", data, directory + 16 * i)
        names.append(name.rstrip(b"\0").decode())
        assert offset + size <= directory
    assert names == ["DECORATE", "MAPINFO", "MAP01", "TEXTMAP", "ENDMAP"]
    assert b"ACS" not in data and b"BEHAVIOR" not in data


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"max_ammo": 0}, "max_ammo"),
        ({"skill": 7}, "skill"),
        ({"start_health": 50}, "start_health"),
        ({"gap": 1.5}, "gap"),
    ],
)
def test_bad_settings_name_the_setting(settings, message):
    with pytest.raises(ValueError, match=message):
        Scenario(**settings)


def test_unknown_setting_names_the_allowed_ones(cache):
    with pytest.raises(ValueError, match="unknown scenario setting.*acid_dmg"):
        DoomDefendLineAcidEnv({"acid_dmg": 2}, cache_dir=cache)


# -- the env API -----------------------------------------------------------------------------------------
def test_spaces_and_mo_gymnasium_conventions(arena):
    obs, info = arena.reset(seed=0)
    assert arena.action_space.n == 11 == len(set(ACTION_NAMES))
    assert obs["screen"].shape == (1, 84, 84) and obs["screen"].dtype == np.uint8
    assert obs["features"].dtype == np.float32 and obs in arena.observation_space
    assert arena.reward_dim == 3 and arena.objective_names == ("kills", "clips", "medkits")
    assert arena.feature_names[:2] == ("health", "ammo")
    _, reward, *_ = arena.step(0)
    assert reward.dtype == np.float32 and reward.shape == (3,) and reward in arena.reward_space


def test_gymnasium_env_checker(cache):
    env = make(cache, ARENA)
    with warnings.catch_warnings():
        # the passive checker warns that a vector reward is not a float (MO-Gymnasium convention)
        warnings.filterwarnings("ignore", message=".*reward.*")
        check_env(env, skip_render_check=True)
    env.close()


def test_registered_id_makes_the_env(cache):
    env = gym.make("oprl/DoomDefendLineAcid-v0", disable_env_checker=True, scenario={"monsters": 0}, cache_dir=cache)
    obs, _ = env.reset(seed=1)
    assert obs["features"][0] == 20
    env.close()


# -- the rules -------------------------------------------------------------------------------------------
def test_start_health_and_ammo(cache):
    env = make(cache)  # the full scenario, acid included
    obs, info = env.reset(seed=0)
    assert obs["features"][:2].tolist() == [20, 5]
    assert (info["health"], info["ammo"]) == (20, 5)
    *_, info = env.step(0)
    # Doom steps take one frame-skipped tick each: no `ticks`, so discount_ticks is not Doom's (TICKING_ENVS)
    assert "ticks" not in info and "doom" not in TICKING_ENVS
    env.close()


def test_clip_gives_five_and_is_refused_at_full_ammo(arena):
    arena.reset(seed=0)
    clip = arena.scenario.item_spots["clip"][0]
    got = walk_to(arena, clip)  # full ammo: the clip stays
    assert got[1] == 0 and arena.engine_view().ammo == 5
    walk_to(arena, (clip[0] + 40, clip[1] + 60))  # off the item: a touch is what picks up
    step_n(arena, "attack", 30)  # empty the pistol
    assert arena.engine_view().ammo == 0
    got = walk_to(arena, clip)
    assert got[1] == 1 and arena.engine_view().ammo == 5


def test_clip_caps_ammo_at_five(arena):
    arena.reset(seed=0)
    while arena.engine_view().ammo > 3:
        arena.step(A["attack"])
    walk_to(arena, arena.scenario.item_spots["clip"][1])
    assert arena.engine_view().ammo == 5  # 3 + 5 capped at 5


def test_medkit_gives_fifteen_caps_at_forty_and_is_refused_at_full_health(cache):
    env = make(cache, ARENA)
    env.reset(seed=0)
    spot = env.scenario.item_spots["medkit"][0]
    got = walk_to(env, spot)
    assert got[2] == 1 and env.engine_view().health == 35
    env.close()
    env = make(cache, replace(ARENA, start_health=30))
    env.reset(seed=0)
    got = walk_to(env, spot)
    assert got[2] == 1 and env.engine_view().health == 40
    env.close()
    env = make(cache, replace(ARENA, start_health=40))
    env.reset(seed=0)
    got = walk_to(env, spot)
    assert got[2] == 0 and env.engine_view().health == 40
    env.close()


@pytest.mark.parametrize("respawn", [60, 175])
def test_items_reappear_after_their_delay(cache, respawn):
    """Pick a clip, step off its spot and wait: the engine's respawn fog marks the clip's return one delay
    later (to one frame-skip step, the resolution tics are read at), and the clip can be picked again."""
    # one round per clip, so emptying the pistol after the first pickup takes one shot
    env = make(cache, replace(ARENA, start_ammo=0, max_ammo=1, clip_ammo=1, item_respawn_tics=respawn))
    env.reset(seed=0)
    spot = env.scenario.item_spots["clip"][0]

    def fog_on_spot():
        return any(o.name == "ItemFog" and math.dist((o.x, o.y), spot) < 8 for o in env.engine_view().objects)

    (picked,) = [tic for tic, got in walk_path(env, spot) if got[1]]
    away, back = (spot[0] + 40, spot[1] + 60), None
    while back is None and env.engine_view().tic < picked + respawn + 100:  # looked at after every step
        view = env.engine_view()
        if math.dist(away, (view.x, view.y)) >= 12:
            env.step(steer(view, away))  # off the spot
        else:  # then empty the pistol (the clip is refused while it is full) and stay put
            env.step(A["attack"] if view.ammo else A["turn_left"])
        back = env.engine_view().tic if fog_on_spot() else None
    assert back is not None, "no respawn fog on the clip's spot"
    assert abs((back - picked) - respawn) <= env.scenario.frame_skip, (picked, back)
    while env.engine_view().ammo:  # the fog may come before the pistol was emptied
        env.step(A["attack"])
    assert any(got[1] for _, got in walk_path(env, spot)), "the clip is not back"
    env.close()


def test_acid_hurts_at_the_set_interval(cache):
    scenario = Scenario(monsters=0, acid_damage=2, acid_interval=24)
    env = make(cache, scenario)
    env.reset(seed=0)
    hits = []
    health = env.engine_view().health
    for _ in range(60):
        env.step(A["turn_left"])
        view = env.engine_view()
        if view.health < health:
            assert health - view.health == 2
            hits.append(view.tic)
        health = view.health
    gaps = np.diff(hits)
    assert len(hits) >= 8 and set(gaps) <= {24, 23, 25}, hits  # a step spans 4 tics: ±1 on the read-out
    assert abs(np.mean(gaps) - 24) < 0.5
    env.close()


def test_the_agent_cannot_leave_its_corridor_and_the_time_limit_is_1000_steps(arena):
    rng = np.random.default_rng(0)
    arena.reset(seed=0)
    s = arena.scenario
    xs, ys = [], []
    terminated = truncated = False
    while not (terminated or truncated) and len(xs) < 2000:
        _, _, terminated, truncated, _ = arena.step(int(rng.choice([0, 0, 0, 1, 2, 4, 5])))
        view = arena.engine_view()
        xs.append(view.x)
        ys.append(view.y)
    assert (len(xs), terminated, truncated) == (1000, False, True)
    assert 16 <= min(xs) and max(xs) <= s.corridor_width - 16
    assert 16 <= min(ys) and max(ys) <= s.corridor_length - 16
    assert max(ys) - min(ys) > s.corridor_length / 3  # it did wander along the corridor


@pytest.fixture(scope="module")
def scripted_episode(cache):
    """One full-rules episode of the scripted agent, with the engine's view at every step."""
    env = make(cache)
    agent = ScriptedAgent(env.scenario)
    env.reset(seed=3)
    agent.reset()
    views, rewards, reward = [env.engine_view()], [], None
    while True:
        _, reward, terminated, truncated, _ = env.step(agent.act(views[-1], reward))
        views.append(env.engine_view())
        rewards.append(reward)
        if terminated or truncated:
            break
    engine = {v: env.game.get_game_variable(v) for v in env.game.get_available_game_variables()}
    env.close()
    return views, np.array(rewards), engine


def test_counts_in_the_reward_match_the_engine(scripted_episode):
    import vizdoom as vzd

    views, rewards, engine = scripted_episode
    totals = rewards.sum(axis=0)
    assert totals[0] == engine[vzd.GameVariable.KILLCOUNT] > 5
    assert totals[1] == engine[vzd.GameVariable.AMMO8] > 0
    assert totals[2] == engine[vzd.GameVariable.AMMO9] > 0


def test_one_shot_kills(scripted_episode):
    views, rewards, _ = scripted_episode
    assert views[-1].hits == rewards[:, 0].sum() > 5  # every hit was a kill


def test_health_and_ammo_never_exceed_their_maxima(scripted_episode):
    views, _, _ = scripted_episode
    assert max(v.health for v in views) <= 40 and max(v.ammo for v in views) <= 5
    assert max(v.health for v in views) > 20  # medkits were taken


def test_three_monsters_and_three_again_after_each_replacement(scripted_episode, cache):
    views, rewards, _ = scripted_episode
    delay = Scenario().monster_respawn_tics
    counts = [sum(o.name == "OprlMonster" for o in v.objects) for v in views]
    assert max(counts) == 3
    kill_tics = [views[i + 1].tic for i in np.flatnonzero(rewards[:, 0])]
    for view, count in zip(views[1:], counts[1:], strict=True):
        recent = [t for t in kill_tics if t <= view.tic]
        if not recent or view.tic - recent[-1] > delay + 8:
            assert count == 3, (view.tic, recent[-3:])
    # successors appear at new random points of the monsters' corridor
    ys = {round(o.y) for v in views for o in v.objects if o.name == "OprlMonster"}
    assert len(ys) > 20


def test_same_seed_same_episode_and_seeds_differ(cache):
    def run(seed):
        env = make(cache)
        obs, _ = env.reset(seed=seed)
        frames, rewards = [obs["screen"]], []
        rng = np.random.default_rng(0)
        for _ in range(60):
            obs, reward, terminated, truncated, _ = env.step(int(rng.integers(11)))
            frames.append(obs["screen"])
            rewards.append(reward)
            if terminated or truncated:
                break
        monsters = sorted((round(o.x), round(o.y)) for o in env.engine_view().objects if o.name == "OprlMonster")
        env.close()
        return np.stack(frames), np.array(rewards), monsters

    a, b, c = run(5), run(5), run(6)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]
    assert not np.array_equal(a[0][: len(c[0])], c[0][: len(a[0])]) or a[2] != c[2]


def test_close_ends_the_engine_process_and_pinning(cache):
    def children():
        me = str(os.getpid())
        found = []
        for pid in filter(str.isdigit, os.listdir("/proc")):
            try:
                stat = Path(f"/proc/{pid}/stat").read_text()
            except OSError:
                continue
            if stat.rsplit(")", 1)[1].split()[1] == me and "vizdoom" in stat:
                found.append(int(pid))
        return found

    before = set(children())
    allowed = os.sched_getaffinity(0)
    env = make(cache, ARENA, cpu=0)
    new = set(children()) - before
    assert len(new) == 1
    assert os.sched_getaffinity(new.pop()) == {0}
    assert os.sched_getaffinity(0) == allowed  # the trainer's own process is not left pinned
    env.close()
    env.close()  # idempotent
    assert set(children()) - before == set()


def test_preview_and_agent_view_pngs(tmp_path, arena):
    from PIL import Image

    obs, _ = arena.reset(seed=0)
    small = save_png(obs["screen"], tmp_path / "agent.png", scale=4)
    assert Image.open(small).size == (336, 336)
    big = preview(tmp_path / "human.png", ARENA, resolution="RES_320X240", steps=2)
    image = np.asarray(Image.open(big))
    assert image.shape == (240, 320, 3) and image.std() > 10


# -- the scripted agent ----------------------------------------------------------------------------------
def test_scripted_agent_beats_a_random_agent(cache):
    env = make(cache)
    agent = ScriptedAgent(env.scenario)
    scripted = [play(env, agent, seed=s)["kills"] for s in range(3)]
    rng = np.random.default_rng(0)
    randoms = []
    for s in range(3):
        env.reset(seed=s)
        kills, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(int(rng.integers(11)))
            kills += reward[0]
            done = terminated or truncated
        randoms.append(kills)
    env.close()
    assert np.mean(scripted) > 5 * max(np.mean(randoms), 1.0)
