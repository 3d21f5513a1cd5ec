"""The environments of the DeePS scripts (SPEC section 2); importing this module registers them.

* ``NoisySparseCartPole-v0``: the classic cart-pole with a continuous force and a sparse reward
  region of relative size ``sparsity`` (Kemertas & Aumentado-Armstrong 2021), optionally with
  randomized rewards (paper, "Noisy cartpole with randomized rewards"), and ``noise_dims`` extra
  observation dimensions of i.i.d. N(0, noise^2) noise.
* ``DistractorDimensions``: that noise as a wrapper, for any env with a Box observation.
* MiniGrid simple crossing (``MiniGrid-SimpleCrossingS9N1-v0``) with the paper's 10 training and
  3 unseen test layouts, and the flattened 147-value egocentric observation used by RAPID (the
  same view of any MiniGrid env). MiniGrid is imported only when a MiniGrid env is built.
* ``eval_seed``: the seeds of every evaluation, apart from every training env's.

It needs gymnasium and numpy only (and MiniGrid for the crossing).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

# ---------------------------------------------------------------------------------------------
# 2.1 Noisy sparse cart-pole
# ---------------------------------------------------------------------------------------------

CARTPOLE_ID = "NoisySparseCartPole-v0"
CARTPOLE_MAX_STEPS = 200


class SparseCartPoleEnv(gym.Env):
    """Cart-pole with a continuous action in [-1, 1] (force 30·a) and a sparse reward.

    The reward is 1 while |x| <= 2.4·sparsity and |theta| <= 12°·sparsity, else 0; as in the
    reference environment the terminating step pays 1 too. With ``randomize_rewards`` every
    rewarded step pays u ~ U(0.5, 1.5) instead of 1. The observation is the 4 state values;
    ``NoisySparseCartPole-v0`` appends the noise dimensions (``DistractorDimensions``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    gravity = 9.8
    masscart = 1.0
    masspole = 0.1
    length = 0.5  # half the pole's length
    force_mag = 30.0
    tau = 0.02  # Euler step, seconds
    x_threshold = 2.4
    theta_threshold_radians = 12 * 2 * math.pi / 360

    def __init__(
        self,
        sparsity: float = 0.01,
        randomize_rewards: bool = False,
        render_mode: str | None = None,
    ):
        if not (isinstance(sparsity, (int, float)) and 0.0 < sparsity <= 1.0):
            raise ValueError(f"sparsity must lie in (0, 1], got {sparsity!r}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.sparsity = float(sparsity)
        self.randomize_rewards = bool(randomize_rewards)
        self.render_mode = render_mode

        high = np.array(
            [self.x_threshold * 2, np.inf, self.theta_threshold_radians * 2, np.inf],
            dtype=np.float32,
        )
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.state: np.ndarray | None = None

    def _in_reward_region(self, x: float, theta: float) -> bool:
        return (
            abs(x) <= self.x_threshold * self.sparsity
            and abs(theta) <= self.theta_threshold_radians * self.sparsity
        )

    def step(self, action):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        force = self.force_mag * float(
            np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0)
        )
        x, x_dot, theta, theta_dot = self.state
        # Classic cart-pole equations (Barto, Sutton & Anderson 1983; gym's CartPoleEnv), Euler step.
        total_mass = self.masspole + self.masscart
        polemass_length = self.masspole * self.length
        costheta, sintheta = math.cos(theta), math.sin(theta)
        temp = (force + polemass_length * theta_dot**2 * sintheta) / total_mass
        thetaacc = (self.gravity * sintheta - costheta * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * costheta**2 / total_mass)
        )
        xacc = temp - polemass_length * thetaacc * costheta / total_mass
        x = x + self.tau * x_dot
        x_dot = x_dot + self.tau * xacc
        theta = theta + self.tau * theta_dot
        theta_dot = theta_dot + self.tau * thetaacc
        self.state = np.array([x, x_dot, theta, theta_dot], dtype=np.float64)

        terminated = bool(abs(x) > self.x_threshold or abs(theta) > self.theta_threshold_radians)
        # The reference environment pays 1 on the terminating step ("fall at once" local optimum).
        rewarded = terminated or self._in_reward_region(x, theta)
        reward = 1.0 if rewarded else 0.0
        if rewarded and self.randomize_rewards:
            reward = float(self.np_random.uniform(0.5, 1.5))
        return self.state.astype(np.float32), reward, terminated, False, {}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-0.05, 0.05, size=4)
        return self.state.astype(np.float32), {}

    def render(self) -> np.ndarray | None:
        """A 400x600 RGB frame: the track, the cart, the pole, and the rewarded region in green."""
        if self.render_mode != "rgb_array" or self.state is None:
            return None
        height, width = 400, 600
        scale = width / (2 * self.x_threshold * 1.25)  # pixels per metre
        frame = np.full((height, width, 3), 255, dtype=np.uint8)
        track_y = 300
        region = self.x_threshold * self.sparsity * scale
        centre = width / 2
        frame[track_y - 2 : track_y + 2, :] = 0
        frame[track_y + 4 : track_y + 8, int(centre - region) : int(centre + region) + 1] = (
            0,
            160,
            0,
        )
        cart_x = centre + self.state[0] * scale
        cart_w, cart_h = 50, 30
        left, right = int(max(cart_x - cart_w / 2, 0)), int(min(cart_x + cart_w / 2, width))
        frame[track_y - cart_h : track_y, left:right] = (60, 60, 60)
        # The pole: points along it, 6 pixels wide, from the cart's top at angle theta.
        pole_len = 2 * self.length * scale
        t = np.linspace(0.0, 1.0, 200)[:, None]
        offsets = np.arange(-3, 4)[None, :]
        xs = cart_x + t * pole_len * math.sin(self.state[2]) + offsets
        ys = track_y - cart_h - t * pole_len * math.cos(self.state[2]) + 0 * offsets
        inside = (xs >= 0) & (xs < width) & (ys >= 0) & (ys < height)
        frame[ys[inside].astype(int), xs[inside].astype(int)] = (200, 130, 60)
        return frame


class DistractorDimensions(gym.ObservationWrapper):
    """Appends ``noise_dims`` values of fresh N(0, noise^2) noise to every observation.

    The noise is drawn from the wrapped env's own generator (``env.unwrapped.np_random``) after
    its reset or step, so seeding the env seeds the noise too. noise = 0 appends zeros. The
    observation becomes float32 (what the networks read).
    """

    def __init__(self, env: gym.Env, noise: float = 0.0, noise_dims: int = 8):
        super().__init__(env)
        if not (isinstance(noise, (int, float)) and noise >= 0.0 and math.isfinite(noise)):
            raise ValueError(f"noise must be a finite number >= 0, got {noise!r}")
        if not (isinstance(noise_dims, (int, np.integer)) and noise_dims >= 0):
            raise ValueError(f"noise_dims must be an integer >= 0, got {noise_dims!r}")
        space = env.observation_space
        if not (isinstance(space, spaces.Box) and len(space.shape) == 1):
            raise ValueError(f"DistractorDimensions needs a flat Box observation, got {space}")
        self.noise, self.noise_dims = float(noise), int(noise_dims)
        extra = np.full(self.noise_dims, np.inf, dtype=np.float32)
        self.observation_space = spaces.Box(
            np.concatenate([space.low.astype(np.float32), -extra]),
            np.concatenate([space.high.astype(np.float32), extra]),
            dtype=np.float32,
        )

    def observation(self, observation):
        noise = (
            self.env.unwrapped.np_random.normal(0.0, self.noise, size=self.noise_dims)
            if self.noise > 0
            else np.zeros(self.noise_dims)
        )
        return np.concatenate([observation, noise]).astype(np.float32)


def noisy_sparse_cartpole(
    sparsity: float = 0.01,
    noise: float = 0.0,
    noise_dims: int = 8,
    randomize_rewards: bool = False,
    render_mode: str | None = None,
) -> gym.Env:
    """The cart-pole with its noise dimensions, without the time limit (gym.make adds it)."""
    return DistractorDimensions(
        SparseCartPoleEnv(sparsity, randomize_rewards, render_mode), noise, noise_dims
    )


gym.register(
    id=CARTPOLE_ID,
    entry_point=noisy_sparse_cartpole,
    max_episode_steps=CARTPOLE_MAX_STEPS,
)


def make_cartpole(
    sparsity: float = 0.01,
    noise: float = 0.0,
    noise_dims: int = 8,
    randomize_rewards: bool = False,
    render_mode: str | None = None,
) -> gym.Env:
    """The training env: ``NoisySparseCartPole-v0`` with a 200-step time limit."""
    return gym.make(
        CARTPOLE_ID,
        sparsity=sparsity,
        noise=noise,
        noise_dims=noise_dims,
        randomize_rewards=randomize_rewards,
        render_mode=render_mode,
    )


def make_eval_cartpole(
    noise: float = 0.0, noise_dims: int = 8, render_mode: str | None = None
) -> gym.Env:
    """The evaluation env of a run: same noise, dense reward (sparsity 1), no randomization."""
    return make_cartpole(1.0, noise, noise_dims, randomize_rewards=False, render_mode=render_mode)


# ---------------------------------------------------------------------------------------------
# 2.2 MiniGrid simple crossing
# ---------------------------------------------------------------------------------------------

CROSSING_ID = "MiniGrid-SimpleCrossingS9N1-v0"
# A layout is fixed by the reset seed; seeds 10 and 11 repeat the layouts of 2 and 0.
TRAIN_LAYOUTS: tuple[int, ...] = tuple(range(10))
TEST_LAYOUTS: tuple[int, ...] = (12, 13, 14)
# The environment has 42 distinct layouts (grid, agent start and direction) over reset seeds
# 0-2999; these are the 32 outside training, each named by the first seed that makes it, the
# paper's 3 test layouts among them. tests/test_envs.py derives them by enumeration.
ALL_UNSEEN_LAYOUTS: tuple[int, ...] = (
    *range(12, 20),
    *(21, 23, 24, 25, 27, 29, 31, 32, 34, 36, 39, 44, 47, 54, 57, 75, 77, 82, 88, 92),
    *(107, 113, 127, 163),
)
CROSSING_OBS_DIM = 7 * 7 * 3


class FlatImageObservation(gym.ObservationWrapper):
    """The 7x7x3 egocentric view as 147 float32 values (raw integer codes, as in RAPID)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.observation_space = spaces.Box(0.0, 255.0, shape=(CROSSING_OBS_DIM,), dtype=np.float32)

    def observation(self, observation):
        return observation["image"].reshape(-1).astype(np.float32)


class LayoutSampler(gym.Wrapper):
    """Draws one of ``layouts`` uniformly at every reset and generates it with that seed.

    ``reset(seed=s)`` seeds the draw (not the layout); later resets continue the same stream.
    ``options={"layout": k}`` forces layout k (it must be one of ``layouts``).
    """

    def __init__(self, env: gym.Env, layouts: Sequence[int]):
        super().__init__(env)
        layouts = tuple(int(k) for k in layouts)
        if len(layouts) == 0:
            raise ValueError("layouts must name at least one layout seed, got an empty set")
        if any(k < 0 for k in layouts):
            raise ValueError(f"layouts must be seeds >= 0, got {layouts}")
        self.layouts = layouts
        self._rng = np.random.default_rng()
        self.layout: int | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = dict(options or {})
        if "layout" in options:
            layout = int(options.pop("layout"))
            if layout not in self.layouts:
                raise ValueError(f"layout must be one of {self.layouts}, got {layout}")
        else:
            layout = self.layouts[int(self._rng.integers(len(self.layouts)))]
        self.layout = layout
        obs, info = self.env.reset(seed=layout, options=options or None)
        info["layout"] = layout
        return obs, info


@functools.cache
def crossing_env_class() -> type:
    """``CrossingEnv``: MiniGrid's crossing env with the agent's view computed in numpy.

    Defined on first use, so that MiniGrid is imported only where a MiniGrid env is built.
    """
    import minigrid.envs
    from minigrid.core.constants import OBJECT_TO_IDX
    from minigrid.core.world_object import Wall

    class CrossingEnv(minigrid.envs.CrossingEnv):
        """MiniGrid's crossing env with the agent's 7x7 view computed in numpy: the same observations.

        MiniGridEnv.gen_obs builds the view cell by cell out of Python objects (a slice of the grid,
        up to four rotations, occlusion, encoding), about 90% of a step's time. Here the grid's
        encoding, fixed within an episode (walls and the goal never change, nothing is carried),
        is computed once per reset, and each step cuts, rotates and occludes its window with
        MiniGrid's rules. A grid with other objects falls back to MiniGrid's own gen_obs.
        tests/test_envs.py checks the two against each other at every step of random episodes.
        """

        SEE_THROUGH = (
            OBJECT_TO_IDX["empty"],
            OBJECT_TO_IDX["goal"],
        )  # objects gen_obs can reproduce

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            self._padded_codes, self._coded_grid = (
                None,
                None,
            )  # the new episode's grid is encoded anew
            return super().reset(seed=seed, options=options)

        def gen_obs(self):
            if self._coded_grid is not self.grid:
                codes = self.grid.encode()  # (width, height, 3), indexed [x, y]
                objects = set(np.unique(codes[..., 0])) - {OBJECT_TO_IDX["wall"]}
                pad = self.agent_view_size
                wall = np.array(Wall().encode(), dtype=np.uint8)
                padded = np.broadcast_to(
                    wall, (codes.shape[0] + 2 * pad, codes.shape[1] + 2 * pad, 3)
                )
                self._padded_codes = padded.copy()
                self._padded_codes[pad:-pad, pad:-pad] = (
                    codes  # outside the grid: walls, as in slice
                )
                self._coded_grid = self.grid
                self._reproducible = objects <= set(self.SEE_THROUGH)
            if not self._reproducible or self.carrying is not None or self.see_through_walls:
                return super().gen_obs()
            size = self.agent_view_size
            top_x, top_y, _, _ = self.get_view_exts()
            view = self._padded_codes[
                top_x + size : top_x + 2 * size, top_y + size : top_y + 2 * size
            ]
            for _ in range(self.agent_dir + 1):  # Grid.rotate_left: new[a, b] = old[w - 1 - b, a]
                view = view[::-1].transpose(1, 0, 2)
            opaque = (view[..., 0] == OBJECT_TO_IDX["wall"]).tolist()
            # Grid.process_vis: from the agent's cell, row by row away from it, light spreads to
            # the neighbours of each visible cell that is not a wall.
            visible = [[False] * size for _ in range(size)]
            visible[size // 2][size - 1] = True
            for j in reversed(range(size)):
                for i in range(size - 1):
                    if visible[i][j] and not opaque[i][j]:
                        visible[i + 1][j] = True
                        if j > 0:
                            visible[i + 1][j - 1] = visible[i][j - 1] = True
                for i in reversed(range(1, size)):
                    if visible[i][j] and not opaque[i][j]:
                        visible[i - 1][j] = True
                        if j > 0:
                            visible[i - 1][j - 1] = visible[i][j - 1] = True
            image = np.where(np.array(visible)[..., None], view, 0).astype(np.uint8)
            image[size // 2, size - 1] = (OBJECT_TO_IDX["empty"], 0, 0)  # the agent's own cell
            return {"image": image, "direction": self.agent_dir, "mission": self.mission}

    return CrossingEnv


def _make_fast_crossing(**kwargs) -> gym.Env:
    import minigrid  # noqa: F401  (registers CROSSING_ID, whose arguments the fast env shares)

    return crossing_env_class()(**{**gym.spec(CROSSING_ID).kwargs, **kwargs})


FAST_CROSSING_ID = "DeePS-SimpleCrossingS9N1-v0"  # CROSSING_ID with the numpy view
gym.register(id=FAST_CROSSING_ID, entry_point=_make_fast_crossing)


def make_minigrid(env_id: str, render_mode: str | None = None) -> gym.Env:
    """Any MiniGrid env with the flat 147-value view (FlatImageObservation)."""
    import minigrid  # noqa: F401  (registers the MiniGrid ids with gymnasium)

    return FlatImageObservation(gym.make(env_id, render_mode=render_mode))


def make_crossing(
    layouts: Sequence[int] = TRAIN_LAYOUTS,
    env_id: str = FAST_CROSSING_ID,
    render_mode: str | None = None,
) -> gym.Env:
    """Simple crossing on the given layout seeds, flat 147-value observation, 324-step limit.

    The reward is MiniGrid's 1 - 0.9·t/324 on reaching the goal, 0 otherwise. env_id=CROSSING_ID
    gives MiniGrid's own env (its gen_obs; same observations, slower) under the same wrappers.
    """
    layouts = tuple(layouts)
    if len(layouts) == 0:
        raise ValueError("layouts must name at least one layout seed, got an empty set")
    return LayoutSampler(make_minigrid(env_id, render_mode), layouts)


def layout_fingerprint(env: gym.Env) -> bytes:
    """Bytes that identify the current crossing layout (grid, agent position and direction)."""
    base = env.unwrapped
    return (
        base.grid.encode().tobytes()
        + bytes(int(v) for v in base.agent_pos)
        + bytes([int(base.agent_dir)])
    )


# ---------------------------------------------------------------------------------------------
# Evaluation seeds
# ---------------------------------------------------------------------------------------------

EVAL_SEED_BASE = 10**9  # above any run seed, so no evaluation shares a training env's seed


def eval_seed(run_seed: int, eval_index: int, episodes: int, stream: int = 0) -> int:
    """First seed of an evaluation's `episodes` consecutive seeds (env i gets seed + i).

    Disjoint across runs (run seeds 0-999), across a run's evaluations, and across its
    evaluation streams (test and unseen layouts) while eval_index * episodes < 100,000.
    """
    if not (0 <= run_seed < 1000 and 0 <= stream < 10 and 0 <= eval_index * episodes < 10**5):
        raise ValueError(
            f"eval_seed needs 0 <= run_seed < 1000, 0 <= stream < 10 and fewer than 100,000 "
            f"evaluation episodes, got run_seed={run_seed}, stream={stream}, "
            f"eval_index={eval_index}, episodes={episodes}"
        )
    return EVAL_SEED_BASE + 10**6 * run_seed + 10**5 * stream + episodes * eval_index
