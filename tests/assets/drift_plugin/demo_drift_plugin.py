"""An example plugin: a user's own gymnasium environment and the state hook evagate needs to start
it from stored states (docs/gymnasium.md, 'Your own environment and hook'). Installed packages
declare the hook in the `evagate.state_hooks` entry-point group (here:
demo_drift_plugin-0.1.dist-info/entry_points.txt)."""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces


class Drift(gymnasium.Env):
    """A point on a line, pushed left (0) or right (1); reward -|x|; it falls off beyond |x| > 5."""

    observation_space = spaces.Box(-10.0, 10.0, (2,), np.float32)
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.v = float(self.np_random.uniform(-1.0, 1.0)), 0.0
        return self._obs(), {}

    def _obs(self) -> np.ndarray:
        return np.array([self.x, self.v], np.float32)

    def step(self, action):
        self.v += 0.1 * (2 * int(action) - 1)
        self.x += self.v
        return self._obs(), -abs(self.x), abs(self.x) > 5.0, False, {}


class DriftHook:
    """evagate's state hook for Drift: the state is (x, v)."""

    def fields(self, env):
        return {"position": (), "velocity": ()}

    def capture(self, env):
        u = env.unwrapped
        return {"position": np.float64(u.x), "velocity": np.float64(u.v)}

    def restore(self, env, state):
        u = env.unwrapped
        u.x, u.v = float(state["position"]), float(state["velocity"])
        return u._obs()


# Imported by evagate before gymnasium.make, so registering here is enough.
gymnasium.register("Drift-v0", entry_point=Drift, max_episode_steps=100)
hook = DriftHook()
