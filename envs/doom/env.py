"""`oprl/DoomDefendLineAcid-v0`: the modified "defend the line" (Sec. VI-A.2) as a vector-reward Gymnasium env.

MO-Gymnasium conventions: the reward is a float32 vector [kills, clips, medkits] per step (main objective
first), with `reward_space`, `reward_dim` and `objective_names`. Counts are exact: kills are the engine's
KILLCOUNT, pickups are the tallies of `scenario.py` (never guessed from health or ammo increases, which a
shot in the same frame-skipped step would hide).

Observation (Appendix C-B): a Dict with
- "screen": the grayscale screen, downsampled to `screen_size` x `screen_size`, uint8, channel-first;
- "features": float32 game features [health, ammo, kills, clips, medkits], the last three being what
  happened during the step; `feature_names` names them so reward rules (eqs. 11-12) can read health and ammo.
"""

from __future__ import annotations

import os
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import vizdoom as vzd
from gymnasium import spaces

from envs.doom.scenario import Scenario, build

# The paper's 11 actions (Sec. VI-A.2): 4 standard ones and 7 combinations, as [forward, left, right, attack].
ACTIONS: tuple[tuple[str, tuple[int, int, int, int]], ...] = (
    ("forward", (1, 0, 0, 0)),
    ("turn_left", (0, 1, 0, 0)),
    ("turn_right", (0, 0, 1, 0)),
    ("attack", (0, 0, 0, 1)),
    ("forward+turn_left", (1, 1, 0, 0)),
    ("forward+turn_right", (1, 0, 1, 0)),
    ("forward+attack", (1, 0, 0, 1)),
    ("turn_left+attack", (0, 1, 0, 1)),
    ("turn_right+attack", (0, 0, 1, 1)),
    ("forward+turn_left+attack", (1, 1, 0, 1)),
    ("forward+turn_right+attack", (1, 0, 1, 1)),
)
ACTION_NAMES = tuple(name for name, _ in ACTIONS)

# Order of the game variables in the generated .cfg.
_HEALTH, _AMMO, _KILLS, _CLIPS, _MEDKITS, _X, _Y, _ANGLE, _HITS = range(9)


class EngineObject(NamedTuple):
    """An actor of the running game (privileged information, for the scripted agent and the tests)."""

    id: int
    name: str
    x: float
    y: float


class EngineView(NamedTuple):
    """What the engine knows and the agent does not see directly."""

    tic: int
    x: float
    y: float
    angle: float
    health: float
    ammo: float
    hits: int
    """Monsters hit by the agent's bullets so far (ViZDoom's HITCOUNT)."""
    objects: tuple[EngineObject, ...]


class DoomDefendLineAcidEnv(gym.Env):
    """The scenario as a Gymnasium env; one ViZDoom engine process per env.

    Args:
        scenario: the scenario settings (a `Scenario` or a dict of its fields); defaults to the paper's rules.
        screen_size: side of the square grayscale observation.
        cpu: a core to pin the engine process to (ARCHITECTURE.md, Measured facts: unpinned it ran up to 3x slower); None = no pin.
        privileged: also collect object positions every step (`engine_view()`), for the scripted agent.
        render_mode: "rgb_array" returns the engine's screen (grayscale, as RGB) from `render()`.
        cache_dir: where the generated WAD and .cfg are kept (default `$OPRL_CACHE/doom` or ~/.cache/oprl/doom).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 35 // 4}
    objective_names = ("kills", "clips", "medkits")
    feature_names = ("health", "ammo", "kills", "clips", "medkits")
    state_feature = "health"  # what OP-RL's weights are shown against (Fig. 10)

    def __init__(
        self,
        scenario: Scenario | dict[str, Any] | None = None,
        *,
        screen_size: int = 84,
        cpu: int | None = None,
        privileged: bool = False,
        render_mode: str | None = None,
        cache_dir: str | Path | None = None,
    ) -> None:
        if isinstance(scenario, dict):
            known = {f.name for f in fields(Scenario)}
            unknown = sorted(set(scenario) - known)
            if unknown:
                raise ValueError(f"unknown scenario setting(s) {unknown}; allowed: {sorted(known)}")
            scenario = replace(Scenario(), **scenario)
        self.scenario = scenario or Scenario()
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}")
        if screen_size < 8:
            raise ValueError(f"screen_size must be >= 8, got {screen_size}")
        self.render_mode = render_mode
        self.screen_size = screen_size
        self.privileged = privileged
        self.cfg_path = build(self.scenario, Path(cache_dir) if cache_dir else None)

        self.action_space: spaces.Discrete = spaces.Discrete(len(ACTIONS))
        self.observation_space = spaces.Dict(
            {
                "screen": spaces.Box(0, 255, (1, screen_size, screen_size), np.uint8),
                # health, ammo, then this step's counts: at most one event per game tic
                "features": spaces.Box(
                    np.zeros(len(self.feature_names), np.float32),
                    np.array(
                        [self.scenario.max_health, self.scenario.max_ammo, *[self.scenario.frame_skip] * 3], np.float32
                    ),
                ),
            }
        )
        self.reward_space = spaces.Box(0.0, float(self.scenario.frame_skip), (len(self.objective_names),), np.float32)
        self.reward_dim = len(self.objective_names)
        self._buttons = [list(b) for _, b in ACTIONS]

        self.game = vzd.DoomGame()
        self.game.load_config(str(self.cfg_path))
        self.game.set_objects_info_enabled(privileged)
        self._init_game(cpu)
        height, width = self.game.get_screen_height(), self.game.get_screen_width()
        # Nearest-neighbour downsampling: one `take` of precomputed flat indices per step (~4 us, 4x less
        # than 2-D fancy indexing).
        rows = np.arange(screen_size) * height // screen_size
        cols = np.arange(screen_size) * width // screen_size
        self._pixels = (rows[:, None] * width + cols[None, :]).ravel()
        self._screen = np.zeros((height, width), np.uint8)
        self._vars = np.zeros(9)
        self._steps = 0

    def _init_game(self, cpu: int | None) -> None:
        """Starts the engine; pinned to `cpu` by pinning this process while it forks, then restoring it."""
        if cpu is None:
            self.game.init()
            return
        allowed = os.sched_getaffinity(0)
        try:
            os.sched_setaffinity(0, {cpu % (os.cpu_count() or 1)})
            self.game.init()
        finally:
            os.sched_setaffinity(0, allowed)

    # -- Gymnasium API -------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        # Each episode's engine seed comes from the env's generator: reset(seed=s) fixes the whole sequence.
        self.game.set_seed(int(self.np_random.integers(2**31 - 1)))
        self.game.new_episode()
        self._steps = 0
        self._read_state()
        features = np.zeros(len(self.feature_names), np.float32)
        features[0], features[1] = self._vars[_HEALTH], self._vars[_AMMO]
        return self._observation(features), self._info()

    def step(self, action):
        if not 0 <= action < len(ACTIONS):  # (cheaper than action_space.contains on the hot path)
            raise ValueError(f"action {action!r} is not in Discrete({len(ACTIONS)})")
        before = self._vars[[_KILLS, _CLIPS, _MEDKITS]].copy()
        self.game.make_action(self._buttons[int(action)], self.scenario.frame_skip)
        self._steps += 1
        self._read_state()
        reward = (self._vars[[_KILLS, _CLIPS, _MEDKITS]] - before).astype(np.float32)
        terminated = self.game.is_player_dead()
        truncated = not terminated and (self._steps >= self.scenario.episode_steps or self.game.is_episode_finished())
        features = np.array([max(self._vars[_HEALTH], 0.0), self._vars[_AMMO], *reward], dtype=np.float32)
        return self._observation(features), reward, terminated, truncated, self._info()

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return np.repeat(self._screen[:, :, None], 3, axis=2)

    def close(self) -> None:
        game = getattr(self, "game", None)
        if game is not None:
            game.close()  # ends the engine process
            del self.game  # (a second close() finds none)

    # -- helpers -------------------------------------------------------------------------------------------
    def _read_state(self) -> None:
        state = self.game.get_state()
        if state is not None:
            assert state.game_variables is not None  # the scenario's cfg declares its game variables
            self._vars = state.game_variables
            self._screen = state.screen_buffer
            self._objects = state.objects if self.privileged else ()
        else:  # episode over (death or the engine's timeout): the counters are still readable
            self._vars = np.array([self.game.get_game_variable(v) for v in self.game.get_available_game_variables()])

    def _observation(self, features: np.ndarray) -> dict[str, np.ndarray]:
        screen = self._screen.ravel().take(self._pixels).reshape(1, self.screen_size, self.screen_size)
        return {"screen": screen, "features": features}

    def _info(self) -> dict[str, Any]:
        return {"health": float(self._vars[_HEALTH]), "ammo": float(self._vars[_AMMO]), "step": self._steps}

    def engine_view(self) -> EngineView:
        """Privileged state: the player's position, angle, health, ammo and every actor (needs privileged=True)."""
        if not self.privileged:
            raise RuntimeError("engine_view() needs DoomDefendLineAcidEnv(privileged=True)")
        objects = tuple(EngineObject(o.id, o.name, o.position_x, o.position_y) for o in self._objects)
        v = self._vars
        return EngineView(
            self.game.get_episode_time(),
            float(v[_X]),
            float(v[_Y]),
            float(v[_ANGLE]),
            float(v[_HEALTH]),
            float(v[_AMMO]),
            int(v[_HITS]),
            objects,
        )
