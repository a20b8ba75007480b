"""Envs with a planted fault, for tests of the env workers; a worker process builds one by its Gymnasium id
in `module:id` form (`mo:planted_envs:HangsOnDeadEngine-v0`), which imports this module there."""

import subprocess
import threading

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class HangsOnDeadEngine(gym.Env):
    """An env with an engine process of its own (a `sleep`), whose step blocks for good once that process is
    gone: what a ViZDoom env does when its engine is killed while it holds the lock of its message queue
    (measured in 3 of 40 kills of a stepping engine; oprl_cli/vec_env.py, `ProcVecEnv._recv`)."""

    def __init__(self):
        self.observation_space = spaces.Box(0.0, 1.0, (1,), np.float32)
        self.action_space = spaces.Discrete(2)
        self.reward_space = spaces.Box(0.0, 1.0, (2,), np.float32)
        self.reward_dim = 2
        self.objective_names = ("main", "aux")
        self.engine = subprocess.Popen(["sleep", "600"])

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        if self.engine.poll() is not None:
            threading.Event().wait()  # never set: the step never returns
        return np.zeros(1, np.float32), np.zeros(2, np.float32), False, False, {}

    def close(self):
        self.engine.kill()
        self.engine.wait()


gym.register("HangsOnDeadEngine-v0", entry_point=HangsOnDeadEngine, max_episode_steps=50)
