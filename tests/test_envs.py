"""Behavioural tests of envs.py (SPEC section 2): cart-pole physics, rewards, noise, seeding,
registration, and the MiniGrid crossing layouts."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import minigrid  # noqa: F401  (registers MiniGrid ids; see test_make_crossing_without_minigrid_import)
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from minigrid.minigrid_env import MiniGridEnv

import envs

REPO_ROOT = Path(__file__).resolve().parents[1]

THETA_LIMIT = 12.0 * math.pi / 180.0  # 12 degrees in radians
X_LIMIT = 2.4
ALL_LAYOUTS = envs.TRAIN_LAYOUTS + envs.TEST_LAYOUTS


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


def reference_cartpole_step(state, action):
    """Independent Euler step of the classic cart-pole with force 30·clip(a, -1, 1)."""
    gravity, m_cart, m_pole, half_len, tau = 9.8, 1.0, 0.1, 0.5, 0.02
    x, x_dot, theta, theta_dot = (float(v) for v in state)
    force = 30.0 * min(max(float(action), -1.0), 1.0)
    m_total = m_cart + m_pole
    sin_t, cos_t = math.sin(theta), math.cos(theta)
    temp = (force + m_pole * half_len * theta_dot**2 * sin_t) / m_total
    theta_acc = (gravity * sin_t - cos_t * temp) / (
        half_len * (4.0 / 3.0 - m_pole * cos_t**2 / m_total)
    )
    x_acc = temp - m_pole * half_len * theta_acc * cos_t / m_total
    return np.array(
        [
            x + tau * x_dot,
            x_dot + tau * x_acc,
            theta + tau * theta_dot,
            theta_dot + tau * theta_acc,
        ]
    )


def cartpole(**kwargs) -> gym.Env:
    """A bare (unwrapped) cart-pole env, already reset with a fixed seed."""
    env = envs.noisy_sparse_cartpole(**kwargs)
    env.reset(seed=0)
    return env


def step_from(env, state, action=0.0):
    """Put the env in ``state`` and take one step with ``action``."""
    env.unwrapped.state = np.array(state, dtype=np.float64)
    return env.step(np.array([action], dtype=np.float64))


def rollout(env, n_steps, seed, hold_state=None):
    """Random-action rollout over ``n_steps`` (resetting on episode end).

    Returns the stacked observations (reset ones included) and the rewards. With ``hold_state``
    the env is put back into that state before every step, so it never terminates.
    """
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    observations, rewards = [obs], []
    for _ in range(n_steps):
        if hold_state is not None:
            env.unwrapped.state = np.array(hold_state, dtype=np.float64)
        obs, reward, terminated, truncated, _ = env.step(
            rng.uniform(-1.0, 1.0, size=1).astype(np.float32)
        )
        observations.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            obs, _ = env.reset()
            observations.append(obs)
    return np.stack(observations), np.array(rewards)


def fingerprints_by_layout(env) -> dict[int, bytes]:
    """Fingerprint of every layout of a LayoutSampler env, forced via reset options."""
    prints = {}
    for k in env.layouts:
        env.reset(options={"layout": k})
        prints[k] = envs.layout_fingerprint(env)
    return prints


def layout_draws(env, n_resets, seed):
    """Layouts (from info) and fingerprints of ``n_resets`` resets, the first one seeded."""
    layouts, prints = [], []
    for i in range(n_resets):
        _, info = env.reset(seed=seed if i == 0 else None)
        layouts.append(info["layout"])
        prints.append(envs.layout_fingerprint(env))
    return layouts, prints


@pytest.fixture(scope="module")
def all_crossing_prints():
    env = envs.make_crossing(ALL_LAYOUTS)
    yield fingerprints_by_layout(env)
    env.close()


# ---------------------------------------------------------------------------------------------
# Cart-pole physics
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("action", [0.7, -1.0, 0.0, 1.0])
@pytest.mark.parametrize(
    "state",
    [
        [0.1, -0.3, 0.05, 0.4],
        [-1.2, 0.8, -0.15, -1.1],
        [0.02, 0.01, -0.03, 0.02],
    ],
)
def test_physics_step_matches_classic_equations(state, action):
    env = cartpole(noise_dims=3)
    obs, *_ = step_from(env, state, action)
    expected = reference_cartpole_step(state, action)
    np.testing.assert_allclose(obs[:4], expected, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(env.unwrapped.state, expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(("action", "clipped"), [(5.0, 1.0), (1.3, 1.0), (-3.0, -1.0)])
def test_actions_beyond_unit_interval_are_clipped(action, clipped):
    state = [0.1, -0.3, 0.05, 0.4]
    env = cartpole(noise_dims=0)
    obs_big, *_ = step_from(env, state, action)
    obs_clip, *_ = step_from(env, state, clipped)
    np.testing.assert_array_equal(obs_big, obs_clip)
    np.testing.assert_allclose(
        obs_big[:4], reference_cartpole_step(state, clipped), rtol=1e-6, atol=1e-7
    )
    # Sanity: the clipped step differs from a weaker push, so clipping is what was tested.
    obs_half, *_ = step_from(env, state, clipped / 2)
    assert not np.array_equal(obs_big, obs_half)


def test_termination_thresholds():
    env = cartpole(noise_dims=0)
    for state, done in [
        ([2.39, 0.0, 0.0, 0.0], False),
        ([2.41, 0.0, 0.0, 0.0], True),
        ([-2.41, 0.0, 0.0, 0.0], True),
        ([0.0, 0.0, 0.99 * THETA_LIMIT, 0.0], False),
        ([0.0, 0.0, -1.01 * THETA_LIMIT, 0.0], True),
    ]:
        _, _, terminated, truncated, _ = step_from(env, state)
        assert terminated is done, state
        assert truncated is False


def test_reset_state_is_uniform_small():
    env = envs.noisy_sparse_cartpole(noise_dims=0)
    starts = np.stack([env.reset(seed=s)[0] for s in range(200)])
    assert np.all(np.abs(starts) <= 0.05)
    assert starts.std(axis=0).min() > 0.02  # actually spread out, not constant


# ---------------------------------------------------------------------------------------------
# Rewards
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("rho", [0.01, 0.1, 0.5])
@pytest.mark.parametrize(
    ("x_frac", "theta_frac", "reward"),
    [
        (0.0, 0.0, 1.0),
        (0.99, 0.0, 1.0),
        (-0.99, 0.0, 1.0),
        (0.0, 0.99, 1.0),
        (0.0, -0.99, 1.0),
        (0.99, -0.99, 1.0),
        (1.0, 0.0, 1.0),  # the boundary itself is inside (<=)
        (0.0, -1.0, 1.0),
        (-1.0, 1.0, 1.0),
        (1.01, 0.0, 0.0),
        (-1.01, 0.0, 0.0),
        (0.0, 1.01, 0.0),
        (0.0, -1.01, 0.0),
        (0.5, 1.01, 0.0),
    ],
)
def test_sparse_reward_region(rho, x_frac, theta_frac, reward):
    # Zero velocities: an Euler step leaves x and theta unchanged, so the state stays put.
    state = [x_frac * X_LIMIT * rho, 0.0, theta_frac * THETA_LIMIT * rho, 0.0]
    env = cartpole(sparsity=rho, noise_dims=0)
    obs, r, terminated, _, _ = step_from(env, state)
    np.testing.assert_allclose(obs[[0, 2]], [state[0], state[2]], rtol=1e-6)
    assert not terminated
    assert r == reward


def test_sparse_reward_follows_the_stepped_state():
    """The reward is judged on the state after the step, computed with the reference equations."""
    rho = 0.1
    env = cartpole(sparsity=rho, noise_dims=0)
    # x moves from inside to outside the region in one step (x_dot = 1 -> dx = 0.02).
    state = [X_LIMIT * rho - 0.01, 1.0, 0.0, 0.0]
    nxt = reference_cartpole_step(state, 0.0)
    assert abs(state[0]) <= X_LIMIT * rho < abs(nxt[0])
    assert step_from(env, state)[1] == 0.0
    # ... and back inside.
    state = [X_LIMIT * rho + 0.01, -1.0, 0.0, 0.0]
    assert step_from(env, state)[1] == 1.0


@pytest.mark.parametrize(
    "state",
    [
        [2.5, 0.0, 0.0, 0.0],
        [-2.5, 0.0, 0.0, 0.0],
        [0.0, 0.0, 1.1 * THETA_LIMIT, 0.0],
        [2.39, 2.0, 0.0, 0.0],  # crosses the wall during the step
    ],
)
@pytest.mark.parametrize("randomize", [False, True])
def test_terminating_step_pays_reward(state, randomize):
    env = cartpole(sparsity=0.01, noise_dims=0, randomize_rewards=randomize)
    _, r, terminated, _, _ = step_from(env, state)
    assert terminated
    if randomize:
        assert 0.5 <= r <= 1.5
    else:
        assert r == 1.0


def test_dense_reward_when_sparsity_is_one():
    env = envs.noisy_sparse_cartpole(sparsity=1.0, noise_dims=0)
    _, rewards = rollout(env, 1000, seed=1)
    np.testing.assert_array_equal(rewards, np.ones_like(rewards))


def test_randomized_rewards_are_uniform_around_one():
    env = envs.noisy_sparse_cartpole(sparsity=1.0, noise_dims=0, randomize_rewards=True)
    _, rewards = rollout(env, 5000, seed=2)
    assert rewards.min() >= 0.5
    assert rewards.max() <= 1.5
    assert abs(rewards.mean() - 1.0) < 0.03
    assert len(np.unique(rewards)) > 4000
    # U(0.5, 1.5) has std 1/sqrt(12) ~ 0.289.
    assert abs(rewards.std() - 1.0 / math.sqrt(12.0)) < 0.02


def test_randomized_sparse_reward_is_zero_outside_region():
    env = cartpole(sparsity=0.1, noise_dims=0, randomize_rewards=True)
    assert step_from(env, [0.5, 0.0, 0.0, 0.0])[1] == 0.0
    assert 0.5 <= step_from(env, [0.0, 0.0, 0.0, 0.0])[1] <= 1.5


# ---------------------------------------------------------------------------------------------
# Observations and noise
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("noise", [0.0, 0.5])
@pytest.mark.parametrize("noise_dims", [0, 3, 8])
def test_observation_shape_and_dtype(noise_dims, noise):
    env = envs.make_cartpole(noise=noise, noise_dims=noise_dims)
    assert env.observation_space.shape == (4 + noise_dims,)
    assert env.observation_space.dtype == np.float32
    obs, _ = env.reset(seed=0)
    step_obs, *_ = env.step(np.array([0.3], dtype=np.float32))
    for o in (obs, step_obs):
        assert o.shape == (4 + noise_dims,)
        assert o.dtype == np.float32
        assert env.observation_space.contains(o)
    np.testing.assert_allclose(step_obs[:4], env.unwrapped.state, rtol=1e-6, atol=1e-7)


def test_zero_noise_dims_are_exactly_zero():
    env = envs.noisy_sparse_cartpole(noise=0.0, noise_dims=8)
    observations, _ = rollout(env, 300, seed=3)
    assert np.all(observations[:, 4:] == 0.0)
    assert np.any(observations[:, :4] != 0.0)


def test_noise_dims_have_requested_std_and_are_fresh():
    sigma = 0.5
    env = envs.noisy_sparse_cartpole(noise=sigma, noise_dims=8)
    observations, _ = rollout(env, 600, seed=4, hold_state=np.zeros(4))
    noise = observations[:, 4:]
    assert abs(noise.std() - sigma) < 0.05 * sigma
    assert abs(noise.mean()) < 0.05
    np.testing.assert_allclose(noise.std(axis=0), sigma, rtol=0.15)  # every dim is noisy
    # Fresh at every step (no two consecutive rows share a value), reset row included.
    assert np.all(noise[1:] != noise[:-1])
    reset_obs, _ = env.reset(seed=5)
    step_obs, *_ = env.step(np.zeros(1, dtype=np.float32))
    assert np.all(reset_obs[4:] != step_obs[4:])
    # Independent across dims: correlations are small.
    corr = np.corrcoef(noise, rowvar=False)
    assert np.abs(corr - np.eye(8)).max() < 0.15


# ---------------------------------------------------------------------------------------------
# Seeding, env checker, registration
# ---------------------------------------------------------------------------------------------


SEEDING_KWARGS = {"sparsity": 0.5, "noise": 0.3, "noise_dims": 4, "randomize_rewards": True}


def seeded_trajectory(seed):
    env = envs.make_cartpole(**SEEDING_KWARGS)
    actions = np.linspace(-1.0, 1.0, 40, dtype=np.float32).reshape(-1, 1)
    obs, _ = env.reset(seed=seed)
    observations, rewards = [obs], []
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(a)
        observations.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            break
    return np.stack(observations), np.array(rewards)


def test_same_seed_same_trajectory():
    obs_a, rew_a = seeded_trajectory(7)
    obs_b, rew_b = seeded_trajectory(7)
    assert len(rew_a) > 5
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(rew_a, rew_b)


def test_different_seeds_differ():
    obs_a, _ = seeded_trajectory(7)
    obs_b, _ = seeded_trajectory(8)
    assert not np.array_equal(obs_a[0], obs_b[0])
    assert not np.array_equal(obs_a[0, 4:], obs_b[0, 4:])


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"sparsity": 1.0, "noise": 0.5, "noise_dims": 3, "randomize_rewards": True},
        {"sparsity": 0.2, "noise": 1.0, "noise_dims": 0, "randomize_rewards": True},
        {"sparsity": 0.01, "noise": 0.1, "noise_dims": 8, "randomize_rewards": False},
    ],
)
@pytest.mark.filterwarnings("ignore:.*Box observation space m")
def test_gymnasium_env_checker_passes(kwargs):
    env = envs.make_cartpole(**kwargs)
    check_env(env.unwrapped)


def test_registered_and_truncates_at_200_steps():
    env = gym.make("NoisySparseCartPole-v0")
    assert env.spec.id == envs.CARTPOLE_ID
    assert env.spec.max_episode_steps == 200
    assert isinstance(env.unwrapped, envs.SparseCartPoleEnv)
    env.reset(seed=0)
    for t in range(1, 201):
        # Hold the pole upright so the episode can only end by the time limit.
        _, reward, terminated, truncated, _ = step_from(env, np.zeros(4))
        assert not terminated
        assert truncated is (t == 200), t
    assert reward == 1.0


def distractors(env: gym.Env) -> envs.DistractorDimensions:
    """The DistractorDimensions wrapper inside ``env``'s chain of wrappers."""
    while not isinstance(env, envs.DistractorDimensions):
        env = env.env
    return env


def test_make_cartpole_passes_arguments():
    env = envs.make_cartpole(sparsity=0.3, noise=0.2, noise_dims=5, randomize_rewards=True)
    base, noise = env.unwrapped, distractors(env)
    assert (base.sparsity, noise.noise, noise.noise_dims, base.randomize_rewards) == (
        0.3,
        0.2,
        5,
        True,
    )
    assert env.spec.max_episode_steps == 200


@pytest.mark.parametrize(("noise", "noise_dims"), [(0.0, 8), (0.5, 3), (1.0, 0)])
def test_eval_cartpole_is_dense_and_keeps_noise(noise, noise_dims):
    env = envs.make_eval_cartpole(noise=noise, noise_dims=noise_dims)
    base = env.unwrapped
    assert base.sparsity == 1.0
    assert distractors(env).noise == noise
    assert distractors(env).noise_dims == noise_dims
    assert base.randomize_rewards is False
    assert env.spec.max_episode_steps == 200
    assert env.observation_space.shape == (4 + noise_dims,)
    # Dense: a step well outside the default sparse region (but not terminal) pays exactly 1.
    env.reset(seed=0)
    assert step_from(env, [1.5, 0.0, 0.15, 0.0])[1] == 1.0


# ---------------------------------------------------------------------------------------------
# Argument validation
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"sparsity": 0.0}, "sparsity"),
        ({"sparsity": -0.1}, "sparsity"),
        ({"sparsity": 1.5}, "sparsity"),
        ({"noise": -0.1}, "noise"),
        ({"noise": math.nan}, "noise"),
        ({"noise_dims": -1}, "noise_dims"),
        ({"noise_dims": 2.5}, "noise_dims"),
    ],
)
def test_bad_cartpole_arguments_raise(kwargs, name):
    with pytest.raises(ValueError, match=name):
        envs.noisy_sparse_cartpole(**kwargs)
    with pytest.raises(ValueError, match=name):
        envs.make_cartpole(**kwargs)


@pytest.mark.parametrize("layouts", [(), []])
def test_empty_crossing_layouts_raise(layouts):
    with pytest.raises(ValueError, match="layouts"):
        envs.make_crossing(layouts)


def test_forcing_a_foreign_layout_raises():
    env = envs.make_crossing(envs.TRAIN_LAYOUTS)
    with pytest.raises(ValueError, match="layout"):
        env.reset(options={"layout": envs.TEST_LAYOUTS[0]})


# ---------------------------------------------------------------------------------------------
# MiniGrid crossing
# ---------------------------------------------------------------------------------------------


def test_make_crossing_without_minigrid_import():
    """``import envs`` alone must be enough to build the crossing env (fresh interpreter)."""
    code = "import envs; env = envs.make_crossing(); print(env.reset(seed=0)[0].shape)"
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == "(147,)"


def minigrid_view(env: gym.Env) -> np.ndarray:
    """MiniGrid's own gen_obs on the env's current state, flattened as the scripts see it."""
    return MiniGridEnv.gen_obs(env.unwrapped)["image"].reshape(-1).astype(np.float32)


def test_numpy_view_equals_minigrids_at_every_step():
    """envs.crossing_env_class()'s numpy view against MiniGrid's gen_obs: every step (turns in all four
    directions, walls cut at the grid's edge, episode ends) of random episodes on all 42 layouts,
    and the reset observations."""
    checked = 0
    for layout in (*envs.TRAIN_LAYOUTS, *envs.ALL_UNSEEN_LAYOUTS):
        env = envs.make_crossing([layout])
        rng = np.random.default_rng(layout)
        obs, _ = env.reset(seed=layout)
        directions = set()
        for _ in range(150):
            assert np.array_equal(obs, minigrid_view(env)), layout
            checked += 1
            directions.add(env.unwrapped.agent_dir)
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(3)))  # left/right/forward
            if terminated or truncated:
                assert np.array_equal(obs, minigrid_view(env)), layout
                obs, _ = env.reset()
        assert directions == {0, 1, 2, 3}, layout
    assert checked == 42 * 150


def test_stock_crossing_env_is_minigrids_own_with_the_same_observations():
    """make_crossing(env_id=CROSSING_ID): MiniGrid's class under the same wrappers, the same
    observations on the same seed and actions as the scripts' numpy-view env."""
    fast, stock = (envs.make_crossing(env_id=i) for i in (envs.FAST_CROSSING_ID, envs.CROSSING_ID))
    assert type(stock.unwrapped) is minigrid.envs.CrossingEnv
    assert isinstance(fast.unwrapped, envs.crossing_env_class())
    (obs_a, _), (obs_b, _) = fast.reset(seed=3), stock.reset(seed=3)
    np.testing.assert_array_equal(obs_a, obs_b)
    for action in np.random.default_rng(0).integers(0, 3, 60):
        obs_a, _, terminated, truncated, _ = fast.step(int(action))
        obs_b, *_ = stock.step(int(action))
        np.testing.assert_array_equal(obs_a, obs_b)
        if terminated or truncated:
            break


def test_numpy_view_falls_back_to_minigrid_for_other_objects():
    """A grid holding an object the numpy view does not model (a closed door hides what is behind
    it) is encoded by MiniGrid's own gen_obs."""
    from minigrid.core.world_object import Door

    env = envs.make_crossing([0])
    env.reset(seed=0)
    base = env.unwrapped
    x, y = base.front_pos
    base.grid.set(x, y, Door("red", is_open=False))
    base._coded_grid = None  # the grid changed in place
    assert not np.array_equal(base.gen_obs()["image"], np.zeros((7, 7, 3)))
    assert np.array_equal(base.gen_obs()["image"], MiniGridEnv.gen_obs(base)["image"])
    assert not base._reproducible


def test_layout_constants():
    assert envs.TRAIN_LAYOUTS == tuple(range(10))
    assert envs.TEST_LAYOUTS == (12, 13, 14)


def test_all_unseen_layouts_are_every_layout_outside_training():
    """Enumerating reset seeds 0-2999 gives 42 distinct layouts (grid, agent start, direction);
    ALL_UNSEEN_LAYOUTS is each one outside training, named by its first seed, test layouts too."""
    env = gym.make(envs.CROSSING_ID)
    first_seed: dict[bytes, int] = {}
    for seed in range(3000):
        env.reset(seed=seed)
        first_seed.setdefault(envs.layout_fingerprint(env), seed)
    env.close()
    assert len(first_seed) == 42
    train_prints = {p for p, s in first_seed.items() if s in envs.TRAIN_LAYOUTS}
    assert len(train_prints) == len(envs.TRAIN_LAYOUTS)
    unseen = sorted(s for p, s in first_seed.items() if p not in train_prints)
    assert envs.ALL_UNSEEN_LAYOUTS == tuple(unseen)
    assert len(unseen) == 32 and set(envs.TEST_LAYOUTS) <= set(unseen)


def test_all_thirteen_layouts_are_distinct(all_crossing_prints):
    assert sorted(all_crossing_prints) == sorted(ALL_LAYOUTS)
    assert len(set(all_crossing_prints.values())) == 13


def test_forced_layout_is_reproducible(all_crossing_prints):
    env = envs.make_crossing(ALL_LAYOUTS)
    for k in (0, 9, 14):
        _, info = env.reset(options={"layout": k})
        assert info["layout"] == k
        assert envs.layout_fingerprint(env) == all_crossing_prints[k]


@pytest.mark.parametrize(
    ("layouts", "n_resets"),
    [(envs.TRAIN_LAYOUTS, 200), (envs.TEST_LAYOUTS, 30)],
    ids=["train", "test"],
)
def test_sampler_only_shows_its_layouts_and_uses_them_all(all_crossing_prints, layouts, n_resets):
    env = envs.make_crossing(layouts)
    drawn, prints = layout_draws(env, n_resets, seed=0)
    assert set(drawn) == set(layouts)  # stays inside the set and uses every layout
    allowed = {all_crossing_prints[k] for k in layouts}
    assert set(prints) <= allowed
    # The fingerprint is that of the layout reported in info.
    assert prints == [all_crossing_prints[k] for k in drawn]


def test_seeded_reset_makes_layout_sequence_reproducible():
    sequences = [
        layout_draws(envs.make_crossing(envs.TRAIN_LAYOUTS), 25, seed=s)[0] for s in (3, 3, 4)
    ]
    assert sequences[0] == sequences[1]
    assert sequences[0] != sequences[2]


def test_crossing_observation_is_flat_raw_image():
    env = envs.make_crossing(envs.TRAIN_LAYOUTS)
    assert env.observation_space.shape == (147,)
    assert env.observation_space.dtype == np.float32
    obs, _ = env.reset(seed=0)
    for action in (None, 2, 1, 2):  # reset, forward, right, forward
        if action is not None:
            obs, *_ = env.step(action)
        image = env.unwrapped.gen_obs()["image"]
        assert image.shape == (7, 7, 3)
        assert obs.shape == (147,)
        assert obs.dtype == np.float32
        np.testing.assert_array_equal(obs, image.reshape(-1).astype(np.float32))
        assert env.observation_space.contains(obs)


# ---------------------------------------------------------------------------------------------
# Provenance
# ---------------------------------------------------------------------------------------------


def test_eval_seeds_are_disjoint_across_runs_evaluations_and_streams():
    """No two evaluation episodes of a five-seed grid share a seed: the cart-pole's 26
    evaluations of 10 episodes, the crossing's 31 test evaluations of 30 (stream 0) and 7
    unseen-layout ones of 320 (stream 1)."""
    families = {"cart-pole": [(0, 26, 10)], "crossing": [(0, 31, 30), (1, 7, 320)]}
    for family, streams in families.items():
        seeds = [
            envs.eval_seed(run_seed, k, episodes, stream) + i
            for run_seed in range(1, 6)
            for stream, evaluations, episodes in streams
            for k in range(evaluations)
            for i in range(episodes)
        ]
        assert len(seeds) == len(set(seeds)), family
        assert min(seeds) >= envs.EVAL_SEED_BASE  # far from any training seed
    with pytest.raises(ValueError, match="run_seed"):
        envs.eval_seed(1000, 0, 10)
    with pytest.raises(ValueError, match="100,000"):
        envs.eval_seed(1, 400, 320)


# ---------------------------------------------------------------------------------------------
# Run plumbing shared by the scripts
# ---------------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------------
# Distractor dimensions on any env
# ---------------------------------------------------------------------------------------------


def test_distractors_on_another_env_are_its_generators_next_normals():
    """On Pendulum-v1 the appended values are the env generator's next N(0, sigma^2) draws
    after each reset and step (computed here from a copy of that generator)."""
    import copy

    env = envs.DistractorDimensions(gym.make("Pendulum-v1"), noise=2.0, noise_dims=5)
    assert env.observation_space.shape == (3 + 5,) and env.observation_space.dtype == np.float32
    assert np.isinf(env.observation_space.high[3:]).all()
    np.testing.assert_array_equal(env.observation_space.high[:3], [1.0, 1.0, 8.0])
    inner = env.env
    obs, _ = env.reset(seed=4)
    rng = copy.deepcopy(inner.unwrapped.np_random)  # after the noise draw of the reset
    for _ in range(3):
        state_before = copy.deepcopy(inner.unwrapped.np_random)
        obs, *_ = env.step(np.array([0.5], dtype=np.float32))
        expected_noise = state_before.normal(0.0, 2.0, size=5)
        np.testing.assert_array_equal(obs[3:], expected_noise.astype(np.float32))
        np.testing.assert_allclose(obs[:3], inner.unwrapped._get_obs(), rtol=1e-6)
        assert obs.dtype == np.float32
    assert not np.array_equal(rng.normal(size=5), obs[3:])  # fresh values, not a repeat


def test_zero_distractor_noise_appends_zeros_and_draws_nothing():
    import copy

    env = envs.DistractorDimensions(gym.make("Pendulum-v1"), noise=0.0, noise_dims=4)
    env.reset(seed=0)
    before = copy.deepcopy(env.unwrapped.np_random).random()
    obs, *_ = env.step(np.zeros(1, dtype=np.float32))
    np.testing.assert_array_equal(obs[3:], np.zeros(4))
    assert env.unwrapped.np_random.random() == before  # the generator did not move


def test_distractors_need_a_flat_box_observation():
    import minigrid  # noqa: F401, F811

    with pytest.raises(ValueError, match="flat Box"):
        envs.DistractorDimensions(gym.make("MiniGrid-Empty-5x5-v0"), 1.0, 2)


def test_cartpole_renders_an_rgb_frame_whose_cart_follows_x():
    env = envs.make_cartpole(render_mode="rgb_array")
    env.reset(seed=0)
    frames = []
    for x in (-1.5, 1.5):
        env.unwrapped.state = np.array([x, 0.0, 0.0, 0.0])
        frame = env.render()
        assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8
        cart_columns = np.flatnonzero((frame[280:300] == (60, 60, 60)).all(axis=-1).any(axis=0))
        frames.append(cart_columns.mean())
    assert frames[0] < 300 < frames[1]  # left of the centre, then right of it
    assert envs.make_cartpole().unwrapped.render() is None  # no render mode: no frame
