"""The modified ViZDoom "defend the line" scenario (paper Sec. VI-A.2): generator, env, scripted agent."""

from envs.doom.scenario import Scenario, build

__all__ = ["Scenario", "build"]
