"""Helpers of the crossing-script tests (SPEC sections 6-9): a tiny stand-in for the crossing env
whose observations, rewards and episode ends are known in advance, and constant stand-ins of
the agent for `evaluate`."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

import envs

PPO, RAPID, DBC, DEEPS = (
    "ppo_crossing.py",
    "rapid_ppo.py",
    "dbc_ppo_crossing.py",
    "deeps_ppo_crossing.py",
)
CROSSING_SCRIPTS = (PPO, RAPID, DBC, DEEPS)
NUM_ACTIONS = 7  # MiniGrid's action set
END_MODES = ("terminated", "truncated", "both")


def cycle_obs(k: int) -> np.ndarray:
    """Observation k of a `CycleEnv` episode: integer codes, 147 float32 values like crossing's."""
    obs = np.zeros(envs.CROSSING_OBS_DIM, dtype=np.float32)
    obs[0], obs[1] = k, 7
    return obs


class CycleEnv(gym.Env):
    """Episodes of exactly `length` steps through observations cycle_obs(0), ..., cycle_obs(length).

    The last step pays `reward` (every other step 0) and ends the episode as `end_mode` says:
    "terminated", "truncated" (a time limit) or "both" (the goal reached on the time limit's
    last step, which MiniGrid reports as terminated and truncated at once). The final
    observation cycle_obs(length) is never a first one, so it tells a phantom step apart.
    """

    metadata = {"render_modes": []}

    def __init__(self, length: int = 5, reward: float = 0.75, end_mode: str = "terminated"):
        assert end_mode in END_MODES
        self.length, self.reward, self.end_mode = length, reward, end_mode
        self.observation_space = spaces.Box(
            0.0, 255.0, shape=(envs.CROSSING_OBS_DIM,), dtype=np.float32
        )
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self.k = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.k = 0
        return cycle_obs(0), {}

    def step(self, action):
        assert self.action_space.contains(int(action))
        self.k += 1
        done = self.k == self.length
        terminated = done and self.end_mode in ("terminated", "both")
        truncated = done and self.end_mode in ("truncated", "both")
        return cycle_obs(self.k), self.reward if done else 0.0, terminated, truncated, {}


def cycle_vector_env(lengths, rewards, end_mode: str = "terminated") -> gym.vector.SyncVectorEnv:
    """One `CycleEnv` per (length, reward), same-step autoreset like the scripts' vector envs."""
    return gym.vector.SyncVectorEnv(
        [lambda n=n, r=r: CycleEnv(n, r, end_mode) for n, r in zip(lengths, rewards)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )


class ConstantAgent:
    """Takes action `action` everywhere; the interface `evaluate` uses."""

    def __init__(self, action: int = 0):
        self.action = action

    def get_action_and_value(self, x: torch.Tensor, action=None):
        chosen = torch.full((x.shape[0],), self.action, dtype=torch.long)
        zeros = torch.zeros(x.shape[0])
        return chosen, zeros, zeros, zeros[:, None], x

    def encoder(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def actor(self, h: torch.Tensor) -> torch.Tensor:
        """Logits that put all the probability on `action`."""
        logits = torch.full((h.shape[0], 7), -1e9)
        logits[:, self.action] = 0.0
        return logits


def crossing_observations(num_steps: int, seed: int = 0) -> np.ndarray:
    """Observations of a random-action walk through the training layouts (resets included)."""
    env = envs.make_crossing(envs.TRAIN_LAYOUTS)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    rows = [obs]
    while len(rows) < num_steps:
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
        rows.append(obs)
    env.close()
    return np.stack(rows)
