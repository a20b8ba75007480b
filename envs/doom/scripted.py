"""A scripted reference agent for the Doom scenario, using privileged engine information.

It aims at the monster needing the least turning and shoots when aligned; it fetches a medkit when one would
not be wasted and a clip when out of ammo. It proves the scenario is winnable, drives the rule tests, and
gives Table III its reference row (our stand-in for the paper's "Human players" row, labelled as scripted).
"""

from __future__ import annotations

import math

import numpy as np

from envs.doom.env import ACTION_NAMES, EngineView
from envs.doom.scenario import Scenario

_A = {name: i for i, name in enumerate(ACTION_NAMES)}


def angle_to(x: float, y: float, angle: float, tx: float, ty: float) -> float:
    """Signed degrees to turn left (positive) to face (tx, ty) from (x, y) facing `angle` (0 = east)."""
    want = math.degrees(math.atan2(ty - y, tx - x))
    return (want - angle + 540.0) % 360.0 - 180.0


def steer(view: EngineView, goal: tuple[float, float], attack: bool = False) -> int:
    """The action that walks towards `goal`: turn on the spot when far off course, else walk (and turn)."""
    turn = angle_to(view.x, view.y, view.angle, *goal)
    if abs(turn) > 25:
        name = "turn_left" if turn > 0 else "turn_right"
    elif abs(turn) > 6:
        name = "forward+turn_left" if turn > 0 else "forward+turn_right"
    else:
        name = "forward"
    return _A[name + "+attack" if attack else name]


class ScriptedAgent:
    """Heuristic controller; `act(view, reward)` after every step (the reward says what was just picked up).

    Args:
        scenario: the rules it plays by (item spots, maxima, respawn delay).
        medkit_below: health at or below which it goes for a medkit (default: when one is not wasted).
        hit_radius: the half-width (map units) it treats as on target when deciding to shoot.
        min_turn: degrees below which it waits for the monster instead of turning (a turn is ~7 degrees).
    """

    def __init__(
        self, scenario: Scenario, medkit_below: int | None = None, hit_radius: float = 16.0, min_turn: float = 4.0
    ) -> None:
        self.scenario = scenario
        self.medkit_below = medkit_below if medkit_below is not None else scenario.max_health - scenario.medkit_health
        self.hit_radius = hit_radius
        self.min_turn = min_turn
        self.reset()

    def reset(self) -> None:
        # tic at which each item spot is expected to hold its item again (0 = there now)
        self._ready = {kind: [0] * len(spots) for kind, spots in self.scenario.item_spots.items()}

    def _note_pickups(self, view: EngineView, reward: np.ndarray | None) -> None:
        if reward is None:
            return
        for kind, count in (("clip", reward[1]), ("medkit", reward[2])):
            if count > 0:
                spots = self.scenario.item_spots[kind]
                nearest = min(range(len(spots)), key=lambda i: math.dist(spots[i], (view.x, view.y)))
                self._ready[kind][nearest] = view.tic + self.scenario.item_respawn_tics

    def _item_goal(self, view: EngineView, kind: str) -> tuple[float, float]:
        """The spot of `kind` that is soonest worth walking to (ready time plus walking time)."""
        spots = self.scenario.item_spots[kind]
        walk_tics_per_unit = 1 / 8.0  # the player walks ~8 map units per tic

        def cost(i: int) -> float:
            walk = math.dist(spots[i], (view.x, view.y)) * walk_tics_per_unit
            return max(self._ready[kind][i] - view.tic, walk)

        return spots[min(range(len(spots)), key=cost)]

    def act(self, view: EngineView, reward: np.ndarray | None = None) -> int:
        """The action index for this step."""
        self._note_pickups(view, reward)
        monsters = [o for o in view.objects if o.name == "OprlMonster"]
        aligned = any(
            abs(angle_to(view.x, view.y, view.angle, m.x, m.y))
            < math.degrees(math.atan2(self.hit_radius, max(math.dist((m.x, m.y), (view.x, view.y)), 1.0)))
            for m in monsters
        )
        shoot = view.ammo > 0 and aligned

        goal = None
        if view.health <= self.medkit_below:
            goal = self._item_goal(view, "medkit")
        elif view.ammo <= 0:
            goal = self._item_goal(view, "clip")
        if goal is not None and math.dist(goal, (view.x, view.y)) > 12:
            return steer(view, goal, attack=shoot)

        if not monsters:
            return _A["turn_left"]
        turn = min((angle_to(view.x, view.y, view.angle, m.x, m.y) for m in monsters), key=abs)
        if shoot:
            return _A["attack"]
        if abs(turn) < self.min_turn:
            # A turn from rest is ~7 degrees at frame skip 4: finer aim is impossible, so wait for the
            # monster to walk into the line of fire ("forward" into the fence is the only standing action).
            return _A["forward"]
        return _A["turn_left"] if turn > 0 else _A["turn_right"]


def play(env, agent: ScriptedAgent, seed: int | None = None) -> dict[str, float]:
    """One episode of `agent` in `env` (a privileged DoomDefendLineAcidEnv); returns its totals."""
    obs, info = env.reset(seed=seed)
    agent.reset()
    totals = np.zeros(3)
    reward = None
    steps = 0
    while True:
        action = agent.act(env.engine_view(), reward)
        obs, reward, terminated, truncated, info = env.step(action)
        totals += reward
        steps += 1
        if terminated or truncated:
            break
    return {"kills": totals[0], "clips": totals[1], "medkits": totals[2], "steps": steps, "died": float(terminated)}
