"""Unit tests of the crossing scripts' module-level functions (SPEC sections 2.2, 6, 7, 8, 9):
argument checks, vector envs and evaluation, the agent and its numpy rollout policy, gradient
clipping, GAE, RAPID's ranking buffer and imitation loss, DBC's losses and DeePS's policy
distance, metric and loss, against hand values."""

from __future__ import annotations

import copy
import hashlib
import math
import subprocess
import sys
from collections import Counter, defaultdict
from dataclasses import fields, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from _crossing_helpers import (
    NUM_ACTIONS,
    ConstantAgent,
    crossing_observations,
    cycle_vector_env,
)

import dbc_ppo_crossing
import deeps_ppo_crossing
import envs
import ppo_crossing
import rapid_ppo

torch.set_num_threads(1)

PPO_MODULES = (ppo_crossing, rapid_ppo, dbc_ppo_crossing, deeps_ppo_crossing)
RANKING_MODULES = (rapid_ppo, deeps_ppo_crossing)
MODEL_MODULES = (dbc_ppo_crossing, deeps_ppo_crossing)


def value_of(agent, x):
    """V(x) = critic(phi(x)), the agent's value head on its encoder."""
    return agent.critic(agent.encoder(x))


def by_name(modules):
    return pytest.mark.parametrize("module", modules, ids=lambda m: m.__name__)


# ---------------------------------------------------------------------------------------------
# check_args (SPEC 1: invalid values stop with one clear message naming the flag)
# ---------------------------------------------------------------------------------------------

BAD_VALUES = [
    (ppo_crossing, "num_minibatches", 0),
    (ppo_crossing, "learning_rate", -1.0),
    (ppo_crossing, "gae_lambda", 1.5),
    (rapid_ppo, "gamma", 2.0),
    (rapid_ppo, "ranking_buffer_size", 0),
    (rapid_ppo, "local_score_coef", -0.1),
    (dbc_ppo_crossing, "bisim_coef", -0.5),
    (dbc_ppo_crossing, "transition_hidden_dim", 0),
    (deeps_ppo_crossing, "aggregation_start", -5),
    (deeps_ppo_crossing, "projection_dim", 0),
    (deeps_ppo_crossing, "imitation_batch_size", 0),
]


@pytest.mark.parametrize(
    "module, field, value", BAD_VALUES, ids=[f"{m.__name__}-{f}" for m, f, _ in BAD_VALUES]
)
def test_check_args_names_the_bad_flag(module, field, value):
    assert module.check_args(module.Args()) == []
    errors = module.check_args(replace(module.Args(), **{field: value}))
    flag = "--" + field.replace("_", "-")
    assert len(errors) == 1, errors
    assert errors[0].startswith(flag + " must ") and errors[0].endswith(f"got {value}")


# Today's ranges: these numeric flags may be 0, every other one must be > 0 (and the seed < 1000,
# gamma and lambda <= 1, DeePS's target rate in (0, 1]).
MAY_BE_ZERO = {
    *("seed", "torch_threads", "gamma", "gae_lambda", "clip_coef", "ent_coef", "vf_coef"),
    *("return_score_coef", "local_score_coef", "global_score_coef", "imitation_steps"),
    *("bisim_coef", "transition_coef", "reward_coef", "aggregation_start", "deeps_coef"),
}
UPPER_BOUNDS = {"seed": 999, "gamma": 1.0, "gae_lambda": 1.0, "deeps_target_tau": 1.0}


@by_name(PPO_MODULES)
def test_every_numeric_flag_has_its_range(module):
    """Each numeric flag alone at -1, at 0 and just past its upper bound: exactly one error, naming
    it, where the value is out of range (num_minibatches stays a divisor of the batch)."""
    numeric = [
        f.name for f in fields(module.Args) if type(getattr(module.Args(), f.name)) in (int, float)
    ]
    assert {"seed", "total_timesteps", "learning_rate", "eval_episodes"} <= set(numeric)
    for name in numeric:
        cases = {-1: False, 0: name in MAY_BE_ZERO}
        if name in UPPER_BOUNDS:
            bound = UPPER_BOUNDS[name]
            cases.update({bound: True, bound + (1 if name == "seed" else 0.01): False})
        for value, valid in cases.items():
            errors = module.check_args(replace(module.Args(), **{name: value}))
            if valid:
                assert errors == [], (name, value, errors)
            else:
                assert len(errors) == 1, (name, value, errors)
                assert errors[0].startswith(f"--{name.replace('_', '-')} must "), errors


class BoxActionImageEnv(gym.Env):
    """MiniGrid's observation layout with a continuous action: not something PPO here can act in."""

    observation_space = gym.spaces.Dict(
        {"image": gym.spaces.Box(0, 255, (7, 7, 3), dtype=np.uint8)}
    )
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)

    def __init__(self, render_mode=None):
        self.render_mode = render_mode


gym.register("DeePSTest-BoxActionImage-v0", entry_point=BoxActionImageEnv)


@by_name(PPO_MODULES)
def test_check_args_of_another_env(module):
    """Another MiniGrid env passes; an unknown id, an env without MiniGrid's view or with a
    continuous action, and the crossing-only flags get one message each naming --env-id or
    the flag."""

    def check(env_id, **kwargs):
        return module.check_args(replace(module.Args(), env_id=env_id, **kwargs))

    assert check("MiniGrid-Empty-5x5-v0") == []
    assert check("MiniGrid-DoorKey-5x5-v0") == []
    [error] = check("MiniGrid-NoSuchEnv-v0")
    assert error.startswith("--env-id MiniGrid-NoSuchEnv-v0: ") and "\n" not in error
    [error] = check("CartPole-v1")
    assert error.startswith("--env-id CartPole-v1: needs MiniGrid's 7x7x3 image view")
    [error] = check("DeePSTest-BoxActionImage-v0")
    assert error.startswith("--env-id DeePSTest-BoxActionImage-v0: needs a Discrete action")
    errors = check("MiniGrid-Empty-5x5-v0", unseen_eval_frequency=10, unseen_eval_episodes=2)
    assert errors == [
        f"--unseen-eval-{flag} applies to {envs.CROSSING_ID} only"
        for flag in ("frequency", "episodes")
    ]


@by_name(PPO_MODULES)
def test_code_version_is_the_commit_or_the_files_hash(module):
    """The commit when the script and envs.py are tracked and unmodified, else "sha256:" and
    the first 16 hex digits of the hash of the two files' bytes."""
    paths = [module.__file__, envs.__file__]
    git = ["git", "-C", str(Path(module.__file__).parent)]
    tracked = subprocess.run([*git, "ls-files", "--error-unmatch", *paths], capture_output=True)
    clean = subprocess.run([*git, "diff", "--quiet", "HEAD", "--", *paths])
    if tracked.returncode == 0 and clean.returncode == 0:
        commit = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True)
        assert module.code_version() == commit.stdout.strip()[:12]
    else:
        digest = hashlib.sha256(b"".join(Path(p).read_bytes() for p in paths)).hexdigest()
        assert module.code_version() == "sha256:" + digest[:12]


@by_name(PPO_MODULES)
def test_check_args_minibatches_must_divide_the_batch(module):
    errors = module.check_args(replace(module.Args(), num_envs=3, num_steps=10, num_minibatches=4))
    assert errors == ["--num-minibatches must divide --num-envs x --num-steps"]


# ---------------------------------------------------------------------------------------------
# Vector envs (SPEC 2.2, STYLE: same-step autoreset, no phantom step) and evaluation
# ---------------------------------------------------------------------------------------------


@by_name(PPO_MODULES)
def test_same_step_autoreset_has_no_phantom_step(module):
    """Replays each sub-env's episodes in a reference env: after an end the returned obs is
    the new episode's first one (a fresh reset of the new layout), info["final_obs"] the final
    one, and every layout drawn is a training layout (all 10 appear over ~100 episodes)."""
    max_steps = (2, 3)  # short episodes: MiniGrid truncates at step_count >= max_steps
    vec = module.make_vector_env(module.Args(), [envs.TRAIN_LAYOUTS] * 2)
    refs = [envs.make_crossing(envs.TRAIN_LAYOUTS) for _ in max_steps]
    for env, ref, limit in zip(vec.envs, refs, max_steps):
        assert env.env.layouts == envs.TRAIN_LAYOUTS  # RecordEpisodeStatistics(LayoutSampler)
        env.unwrapped.max_steps = ref.unwrapped.max_steps = limit
    obs, infos = vec.reset(seed=3)
    layouts = [int(k) for k in infos["layout"]]
    for i, ref in enumerate(refs):
        np.testing.assert_array_equal(obs[i], ref.reset(options={"layout": layouts[i]})[0])
    lengths, moved, rng = [0, 0], 0, np.random.default_rng(0)
    for _ in range(150):
        actions = rng.integers(0, NUM_ACTIONS, size=2)
        obs, rewards, terminations, truncations, infos = vec.step(actions)
        for i, ref in enumerate(refs):
            ref_obs, ref_reward, ref_term, ref_trunc, _ = ref.step(int(actions[i]))
            lengths[i] += 1
            assert (terminations[i], truncations[i]) == (ref_term, ref_trunc)
            assert rewards[i] == pytest.approx(ref_reward)
            if not (ref_term or ref_trunc):
                assert "_final_obs" not in infos or not infos["_final_obs"][i]
                np.testing.assert_array_equal(obs[i], ref_obs)
                continue
            np.testing.assert_array_equal(infos["final_obs"][i], ref_obs)
            assert infos["final_info"]["episode"]["l"][i] == lengths[i] <= max_steps[i]
            layouts.append(int(infos["layout"][i]))
            np.testing.assert_array_equal(obs[i], ref.reset(options={"layout": layouts[-1]})[0])
            moved += not np.array_equal(obs[i], infos["final_obs"][i])
            lengths[i] = 0
    assert len(layouts) > 100 and moved > 50  # the check tells final and first views apart
    assert set(layouts) == set(envs.TRAIN_LAYOUTS)
    vec.close()


@by_name(PPO_MODULES)
def test_evaluate_counts_the_first_episode_of_each_env(module):
    """Env i pays rewards[i] on step lengths[i]; shorter envs restart and pay again while the
    longest runs, which must not count."""
    eval_envs = cycle_vector_env(lengths=(2, 5, 3), rewards=(0.25, 1.0, 0.5))
    returns = module.evaluate(ConstantAgent(), eval_envs, seed=0, device="cpu")
    np.testing.assert_allclose(returns, [0.25, 1.0, 0.5])
    assert returns.shape == (3,)


def test_evaluate_on_the_test_layouts():
    """One return per eval env, of its first episode: 0, or 1 - 0.9 t / 12 for the goal reached
    at step t of the 12-step limit; the eval envs show only their test layout."""
    layouts = [(k,) for k in envs.TEST_LAYOUTS for _ in range(2)]
    eval_envs = ppo_crossing.make_vector_env(ppo_crossing.Args(), layouts)
    for env in eval_envs.envs:
        env.unwrapped.max_steps = 12
    torch.manual_seed(0)
    agent = ppo_crossing.Agent(envs.CROSSING_OBS_DIM, NUM_ACTIONS)
    returns = ppo_crossing.evaluate(agent, eval_envs, seed=5, device="cpu")
    assert returns.shape == (6,)
    possible = [0.0, *(1 - 0.9 * t / 12 for t in range(1, 13))]
    assert all(np.isclose(possible, r).any() for r in returns), returns
    assert [env.env.layout for env in eval_envs.envs] == [k for (k,) in layouts]
    _, infos = eval_envs.reset(seed=9)
    assert list(infos["layout"]) == [k for (k,) in layouts]


# ---------------------------------------------------------------------------------------------
# Agent (SPEC 6)
# ---------------------------------------------------------------------------------------------


@by_name(PPO_MODULES)
def test_agent_architecture_and_init(module):
    agent = module.Agent(envs.CROSSING_OBS_DIM, NUM_ACTIONS)
    shapes = [tuple(p.shape) for p in agent.parameters()]
    assert shapes == [(64, 147), (64,), (64, 64), (64,), (7, 64), (7,), (1, 64), (1,)]
    assert [type(m).__name__ for m in agent.encoder] == ["Linear", "Tanh", "Linear", "Tanh"]
    # Orthogonal rows scaled by the gains: sqrt(2) (encoder), 0.01 (policy), 1 (value).
    for layer, gain in ((agent.encoder[2], math.sqrt(2)), (agent.actor, 0.01), (agent.critic, 1)):
        w = layer.weight.detach()
        torch.testing.assert_close(w @ w.T, gain**2 * torch.eye(w.shape[0]), atol=1e-5, rtol=0)
        assert torch.count_nonzero(layer.bias) == 0


@by_name(PPO_MODULES)
@pytest.mark.parametrize(
    "bias", [(0.0, 1.0, 2.0, -1.0), (-60.0, 0.0, 0.5, -60.0)], ids=["spread", "two-actions"]
)
def test_sampled_actions_follow_softmax(module, bias):
    torch.manual_seed(0)
    agent = module.Agent(obs_dim=5, num_actions=4, feature_dim=8)
    with torch.no_grad():
        agent.actor.weight.zero_()
        agent.actor.bias.copy_(torch.tensor(bias))
    n = 20_000
    with torch.no_grad():
        actions, _, _, _, _ = agent.get_action_and_value(torch.randn(n, 5))
    assert actions.shape == (n,) and actions.dtype == torch.long
    counts = torch.bincount(actions, minlength=4).double()
    probs = torch.softmax(torch.tensor(bias, dtype=torch.float64), dim=0)
    support = probs > 1e-12
    assert torch.all(counts[~support] == 0)  # probability e^-60: never drawn
    expected = n * probs[support]
    chi2 = float(((counts[support] - expected) ** 2 / expected).sum())
    assert chi2 < 25.0, (counts, expected)  # <= 3 degrees of freedom: p < 2e-5


@by_name(PPO_MODULES)
def test_log_prob_entropy_value_match_categorical(module):
    torch.manual_seed(1)
    agent = module.Agent(obs_dim=6, num_actions=NUM_ACTIONS, feature_dim=16)
    with torch.no_grad():
        agent.actor.weight.mul_(300.0)  # a peaked policy, not the near-uniform init
    x, given = torch.randn(32, 6), torch.randint(0, NUM_ACTIONS, (32,))
    action, log_prob, entropy, value, h = agent.get_action_and_value(x, given)
    dist = torch.distributions.Categorical(logits=agent.actor(agent.encoder(x)))
    assert torch.equal(action, given)
    assert log_prob.shape == entropy.shape == (32,) and value.shape == (32, 1)
    torch.testing.assert_close(log_prob, dist.log_prob(given))
    torch.testing.assert_close(entropy, dist.entropy())
    assert float(entropy.detach().min()) < 0.5 * math.log(
        NUM_ACTIONS
    )  # the peaked policy is tested
    torch.testing.assert_close(h, agent.encoder(x))
    torch.testing.assert_close(value, value_of(agent, x))
    # A sampled action's log-probability is that of the action returned.
    sampled, sampled_log_prob, _, _, _ = agent.get_action_and_value(x)
    torch.testing.assert_close(sampled_log_prob, dist.log_prob(sampled))


# The actor's weight scale: the near-uniform init, a spread and a peaked policy.
ACTOR_SCALES = {"init": 1.0, "spread": 30.0, "peaked": 300.0}


@by_name(PPO_MODULES)
@pytest.mark.parametrize("scale", ACTOR_SCALES)
def test_rollout_policy_samples_as_the_torch_forward(module, scale):
    """The numpy rollout policy, on the same weights and the same torch uniforms, samples the
    actions the torch forward samples, at batch size 1 (as in the rollout) and batched; the
    log-probabilities and values recomputed by the batched torch forward are the torch
    forward's, and the numpy value (the bootstrap's) matches the torch value."""
    torch.manual_seed(2)
    agent = module.Agent(envs.CROSSING_OBS_DIM, NUM_ACTIONS)
    with torch.no_grad():
        agent.actor.weight.mul_(ACTOR_SCALES[scale])
    x_np = crossing_observations(3000)
    x = torch.as_tensor(x_np)
    policy = module.RolloutPolicy(agent)
    torch.manual_seed(3)
    with torch.no_grad():
        actions, log_probs, _, values, _ = agent.get_action_and_value(x)
    torch.manual_seed(3)
    np_actions = policy.sample(x_np, torch.rand(len(x), 1).numpy())
    assert np_actions.dtype == np.int64 and np_actions.shape == (len(x),)
    np.testing.assert_array_equal(np_actions, actions.numpy())
    assert len(np.unique(np_actions)) > (1 if scale == "peaked" else 5)
    with torch.no_grad():
        _, recomputed, _, recomputed_values, _ = agent.get_action_and_value(
            x, torch.as_tensor(np_actions)
        )
    torch.testing.assert_close(recomputed, log_probs)
    torch.testing.assert_close(recomputed_values, values)
    np.testing.assert_allclose(policy.value(x_np), values[:, 0].numpy(), rtol=1e-5, atol=1e-6)
    # Batch size 1, the rollout's uniforms drawn at once: torch draws them in the same order.
    torch.manual_seed(4)
    with torch.no_grad():
        one_by_one = [int(agent.get_action_and_value(x[t : t + 1])[0]) for t in range(300)]
    torch.manual_seed(4)
    uniforms = torch.rand(300, 1, 1).numpy()
    rollout = [int(policy.sample(x_np[t : t + 1], uniforms[t])[0]) for t in range(300)]
    assert rollout == one_by_one


@by_name(PPO_MODULES)
def test_rollout_policy_copies_the_weights(module):
    """The rollout's policy is a snapshot: a later update of the agent does not reach it."""
    agent = module.Agent(envs.CROSSING_OBS_DIM, NUM_ACTIONS)
    x = crossing_observations(50)
    policy = module.RolloutPolicy(agent)
    before = policy.value(x).copy()
    with torch.no_grad():
        for p in agent.parameters():
            p.add_(1.0)
    np.testing.assert_array_equal(policy.value(x), before)


@by_name(PPO_MODULES)
@pytest.mark.parametrize("max_norm", [0.05, 100.0], ids=["clipped", "unclipped"])
def test_clip_grad_norm_is_torchs(module, max_norm):
    """clip_grad_norm scales the gradients as nn.utils.clip_grad_norm_ does (parameters
    without a gradient left alone) and returns the same total norm."""
    torch.manual_seed(5)
    nets = [module.Agent(6, NUM_ACTIONS, 16) for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    frozen = torch.nn.Parameter(torch.ones(3))  # no gradient, like psi before DeePS's switch
    x = torch.randn(20, 6)
    for net in nets:
        _, log_prob, entropy, value, _ = net.get_action_and_value(x, torch.arange(20) % 7)
        (log_prob.sum() + entropy.sum() + value.sum()).backward()
    norm = module.clip_grad_norm([*nets[0].parameters(), frozen], max_norm)
    expected = torch.nn.utils.clip_grad_norm_([*nets[1].parameters(), frozen], max_norm)
    torch.testing.assert_close(norm, expected)
    assert (norm > max_norm) == (max_norm == 0.05) and frozen.grad is None
    for p, q in zip(nets[0].parameters(), nets[1].parameters()):
        torch.testing.assert_close(p.grad, q.grad)


# ---------------------------------------------------------------------------------------------
# GAE (SPEC 6: truncation bootstraps V(final obs) through the reward; no bootstrap across ends)
# ---------------------------------------------------------------------------------------------

GAMMA, LAMBDA = 0.9, 0.8  # gamma * lambda = 0.72
# Env 0: step 1 is truncated (its reward 2.3 = 0.5 + 0.9 * V(final obs) with V(final obs) = 2),
# step 3 terminates. Env 1 runs through all five steps.
GAE_REWARDS = [[0.1, 0.0], [2.3, 0.0], [0.0, 0.0], [1.0, 0.0], [0.4, 1.0]]
GAE_VALUES = [[1.0, 0.5], [2.0, 0.5], [0.5, 0.5], [1.5, 0.5], [0.2, 0.5]]
GAE_ENDS = [[0, 0], [1, 0], [0, 0], [1, 0], [0, 0]]
GAE_NEXT_VALUE = [3.0, 1.0]
# Env 0, backwards:  t4  delta = 0.4 + 0.9*3.0 - 0.2 = 2.9                      A4 = 2.9
#                    t3  (end) delta = 1.0 - 1.5 = -0.5                          A3 = -0.5
#                    t2  delta = 0 + 0.9*1.5 - 0.5 = 0.85,   A2 = 0.85 + 0.72*(-0.5) = 0.49
#                    t1  (end) delta = 2.3 - 2.0 = 0.3                           A1 = 0.3
#                    t0  delta = 0.1 + 0.9*2.0 - 1.0 = 0.9,  A0 = 0.9 + 0.72*0.3 = 1.116
# Env 1:             t4  delta = 1 + 0.9*1.0 - 0.5 = 1.4                         A4 = 1.4
#                    t<4 delta = 0 + 0.9*0.5 - 0.5 = -0.05,  A_t = -0.05 + 0.72*A_{t+1}
ENV1_ADV = [1.4]
for _ in range(4):
    ENV1_ADV.insert(0, -0.05 + 0.72 * ENV1_ADV[0])
GAE_ADVANTAGES = [[a0, a1] for a0, a1 in zip([1.116, 0.3, 0.49, -0.5, 2.9], ENV1_ADV)]


def f32(rows) -> np.ndarray:
    return np.array(rows, dtype=np.float32)


def gae(module, rewards=GAE_REWARDS, values=GAE_VALUES):
    """compute_gae on the rollout's numpy float32 storage."""
    return module.compute_gae(
        f32(rewards), f32(values), f32(GAE_ENDS), f32(GAE_NEXT_VALUE), GAMMA, LAMBDA
    )


@by_name(PPO_MODULES)
def test_compute_gae_hand_values(module):
    np.testing.assert_allclose(ENV1_ADV, [0.245651584, 0.4106272, 0.63976, 0.958, 1.4])
    advantages, returns = gae(module)
    assert advantages.shape == returns.shape == (5, 2)
    assert advantages.dtype == returns.dtype == np.float32
    np.testing.assert_allclose(advantages, GAE_ADVANTAGES, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(returns, np.add(GAE_ADVANTAGES, GAE_VALUES), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(returns[:, 0], [2.116, 2.3, 0.99, 1.0, 3.1], rtol=1e-6)


@by_name(PPO_MODULES)
def test_compute_gae_does_not_bootstrap_across_episode_ends(module):
    """Env 0 ends at steps 1 and 3. Changing its rewards and values from step 2 on leaves its
    advantages at steps 0-1 alone; changing the value after the rollout moves only step 4."""
    advantages, _ = gae(module)
    rewards = [[r0 + 5.0 * (t >= 2), r1] for t, (r0, r1) in enumerate(GAE_REWARDS)]
    values = [[v0 - 3.0 * (t >= 2), v1] for t, (v0, v1) in enumerate(GAE_VALUES)]
    changed, _ = gae(module, rewards, values)
    torch.testing.assert_close(changed[:2, 0], advantages[:2, 0])
    assert np.all(np.abs(changed[2:, 0] - advantages[2:, 0]) > 1.0)
    torch.testing.assert_close(changed[:, 1], advantages[:, 1])
    shifted, _ = module.compute_gae(
        f32(GAE_REWARDS), f32(GAE_VALUES), f32(GAE_ENDS), f32([13.0, 1.0]), 0.9, 0.8
    )
    torch.testing.assert_close(shifted[:4], advantages[:4])
    assert float(shifted[4, 0] - advantages[4, 0]) == pytest.approx(0.9 * 10.0, rel=1e-6)


# ---------------------------------------------------------------------------------------------
# RAPID's ranking buffer (SPEC 7)
# ---------------------------------------------------------------------------------------------

COEFS = (1.0, 0.1, 0.001)


def episode(*codes: int, obs_dim: int = 4) -> np.ndarray:
    """Observations with first value `code` (integer codes as float32, like crossing's)."""
    obs = np.zeros((len(codes), obs_dim), dtype=np.float32)
    obs[:, 0] = codes
    return obs


def score(ret: float, counts_of_rows: list[int], local: float) -> float:
    """S = 1.0 R + 0.1 local + 0.001 mean_t 1/sqrt(N(o_t))."""
    novelty = np.mean([1 / math.sqrt(n) for n in counts_of_rows])
    return COEFS[0] * ret + COEFS[1] * local + COEFS[2] * novelty


@by_name(RANKING_MODULES)
def test_local_score_is_distinct_over_length(module):
    buf = module.RankingBuffer(capacity=20, obs_dim=4, coefs=(0.0, 1.0, 0.0))
    buf.insert(episode(1, 1, 2, 2), np.array([0, 1, 2, 3]), 1.0)
    np.testing.assert_allclose(buf.local, [0.5] * 4)
    np.testing.assert_allclose(buf.scores, [0.5] * 4)
    buf.insert(episode(3, 1, 4), np.array([0, 1, 2]), 0.0)  # 3 distinct of 3
    np.testing.assert_allclose(buf.scores, [0.5] * 4 + [1.0] * 3)
    assert buf.scores.shape == (len(buf),) == (7,)


@by_name(RANKING_MODULES)
def test_scores_count_dropped_episodes_and_are_recomputed(module):
    """Capacity 5. Observations a..e are codes 1..5:
    ep0 [a, b] R=0     ep1 [a, c, c] R=1     ep2 [d, e] R=0.5     ep3 [a, d] R=0
    ep2 overflows the buffer (7 rows): ep0 scores lowest and is dropped; ep3 is dropped too.
    N(a) = 3 counts ep0 and ep3 although neither is retained."""
    a, b, c, d, e = 1, 2, 3, 4, 5
    buf = module.RankingBuffer(capacity=5, obs_dim=4, coefs=COEFS)
    buf.insert(episode(a, b), np.array([0, 1]), 0.0)
    buf.insert(episode(a, c, c), np.array([2, 3, 4]), 1.0)
    np.testing.assert_allclose(
        buf.scores, [score(0.0, [2, 1], 1.0)] * 2 + [score(1.0, [2, 2, 2], 2 / 3)] * 3
    )
    buf.insert(episode(d, e), np.array([5, 6]), 0.5)
    ep1_before, ep2_before = score(1.0, [2, 2, 2], 2 / 3), score(0.5, [1, 1], 1.0)
    np.testing.assert_array_equal(buf.obs[:, 0], [a, c, c, d, e])
    np.testing.assert_allclose(buf.scores, [ep1_before] * 3 + [ep2_before] * 2)

    buf.insert(episode(a, d), np.array([0, 1]), 0.0)
    assert len(buf) == 5 and buf.num_episodes == 4
    np.testing.assert_array_equal(buf.obs[:, 0], [a, c, c, d, e])
    np.testing.assert_array_equal(buf.actions, [2, 3, 4, 5, 6])
    counts = buf.counts[buf.observation_ids(episode(a, b, c, d, e))]
    np.testing.assert_array_equal(counts, [3, 1, 2, 2, 1])
    # By hand: ep1 = 1 + 0.1 * 2/3 + 0.001 * (1/sqrt(3) + 2/sqrt(2)) / 3,
    #          ep2 = 0.5 + 0.1 * 1 + 0.001 * (1/sqrt(2) + 1/sqrt(1)) / 2.
    ep1 = 1 + 0.1 * 2 / 3 + 0.001 * (1 / math.sqrt(3) + 2 / math.sqrt(2)) / 3
    ep2 = 0.6 + 0.001 * (1 / math.sqrt(2) + 1) / 2
    np.testing.assert_allclose(buf.scores, [ep1] * 3 + [ep2] * 2, rtol=1e-12)
    # The retained episodes' scores changed with the later episode's observations.
    assert ep1 < ep1_before - 1e-5 and ep2 < ep2_before - 1e-4


class ReferenceRanking:
    """The ranking rule written out row by row: all scores recomputed at each insert, then the
    best `capacity` rows kept (ties: the older row), in insertion order."""

    def __init__(self, capacity: int):
        self.capacity, self.rows, self.scores = capacity, [], []
        self.counts: Counter = Counter()
        self.num_episodes = 0

    def insert(self, obs: np.ndarray, actions: np.ndarray, ret: float) -> None:
        keys = [tuple(row) for row in obs]
        self.counts.update(keys)
        local = len(set(keys)) / len(keys)
        self.rows += [(self.num_episodes, k, a, ret, local) for k, a in zip(keys, actions)]
        self.num_episodes += 1
        novelty = defaultdict(list)
        for ep, key, _, _, _ in self.rows:
            novelty[ep].append(1 / math.sqrt(self.counts[key]))
        scores = [
            COEFS[0] * ret + COEFS[1] * local + COEFS[2] * np.mean(novelty[ep])
            for ep, _, _, ret, local in self.rows
        ]
        best = sorted(range(len(scores)), key=lambda i: (-scores[i], i))[: self.capacity]
        self.rows = [self.rows[i] for i in sorted(best)]
        self.scores = [scores[i] for i in sorted(best)]


@by_name(RANKING_MODULES)
def test_buffer_keeps_the_best_rows_within_capacity(module):
    """Many random episodes over a small observation alphabet (so counts change everywhere):
    after every insert the buffer holds exactly the reference's rows, scores and actions."""
    rng = np.random.default_rng(0)
    capacity = 60
    buf, ref = module.RankingBuffer(capacity, 4, COEFS, seed=0), ReferenceRanking(capacity)
    total = 0
    for _ in range(150):
        length = int(rng.integers(1, 26))
        obs = np.zeros((length, 4), dtype=np.float32)
        obs[:, :2] = rng.integers(0, 6, size=(length, 2))
        actions = rng.integers(0, NUM_ACTIONS, size=length)
        ret = float(rng.uniform(0.0, 0.3))
        buf.insert(obs, actions, ret)
        ref.insert(obs, actions, ret)
        total += length
        assert len(buf) == len(ref.rows) == min(total, capacity)
        np.testing.assert_allclose(buf.scores, ref.scores, rtol=1e-12)
        np.testing.assert_array_equal(buf.obs, np.array([k for _, k, _, _, _ in ref.rows]))
        np.testing.assert_array_equal(buf.actions, [a for _, _, a, _, _ in ref.rows])
    assert buf.num_episodes == 150


@by_name(RANKING_MODULES)
def test_sample_draws_retained_rows_with_their_actions(module):
    """Each observation code k is stored with action k % 7; episodes of low return are cut,
    and samples only ever show retained (obs, action) rows."""
    buf = module.RankingBuffer(capacity=30, obs_dim=4, coefs=COEFS, seed=3)
    rng = np.random.default_rng(1)
    for ep in range(12):
        codes = np.arange(ep * 10, ep * 10 + 8)
        buf.insert(episode(*codes), codes % NUM_ACTIONS, float(rng.uniform()))
    assert len(buf) == 30
    retained = set(buf.obs[:, 0].astype(int))
    obs, actions = buf.sample(6000)
    assert obs.shape == (6000, 4) and actions.shape == (6000,)
    codes = obs[:, 0].astype(int)
    assert set(codes) == retained  # every retained row is drawn, nothing else
    np.testing.assert_array_equal(actions, codes % NUM_ACTIONS)
    # Uniform over rows (codes are distinct here): 200 expected per row, sd ~14.
    counts = np.bincount(codes)[sorted(retained)]
    assert counts.min() > 200 - 6 * 14 and counts.max() < 200 + 6 * 14


@by_name(RANKING_MODULES)
def test_observation_ids_are_stable_and_distinct(module):
    obs = crossing_observations(400, seed=2)
    buf = module.RankingBuffer(capacity=100, obs_dim=envs.CROSSING_OBS_DIM)
    ids = buf.observation_ids(obs)
    distinct_rows, inverse = np.unique(obs, axis=0, return_inverse=True)
    assert 20 < len(distinct_rows) < 400  # real crossing views repeat
    assert len(np.unique(ids)) == len(distinct_rows)
    # Equal rows share an id, distinct rows get distinct ids.
    for group in range(len(distinct_rows)):
        assert len(set(ids[inverse.ravel() == group])) == 1
    for start in range(0, 400, 50):
        buf.insert(obs[start : start + 50], np.zeros(50, dtype=np.int64), 0.0)
    np.testing.assert_array_equal(buf.observation_ids(obs[::-1]), ids[::-1])
    # N(o) counts every inserted row, those of the dropped episodes too (capacity 100 < 400).
    assert len(buf) == 100
    np.testing.assert_array_equal(buf.counts[ids], np.bincount(inverse.ravel())[inverse.ravel()])
    # A one-code change is another observation.
    changed = obs[:1].copy()
    changed[0, 100] += 1
    assert buf.observation_ids(changed)[0] not in ids


def python_lines_executed(fn) -> int:
    """How many lines of Python code fn() executes, in every function it calls (sys.settrace's
    "line" events). Work done inside numpy's C loops executes no Python line."""
    count = 0

    def tracer(frame, event, arg):
        nonlocal count
        count += event == "line"
        return tracer

    sys.settrace(tracer)
    try:
        fn()
    finally:
        sys.settrace(None)
    return count


@by_name(RANKING_MODULES)
def test_insert_into_a_full_buffer_is_vectorized(module):
    """One insert (a 324-step episode) into a full 10,000-row buffer of real crossing
    observations recomputes every row's score in numpy (SPEC 7): it executes the same number of
    Python lines as an insert into a 1,000-row buffer, give or take a few, and far fewer than
    the buffer's 10,000 rows. A Python loop over the rows (or over the counts) would execute
    at least one line per row. Counting lines, not timing, makes the check independent of the
    machine and of what else runs on it."""
    obs = crossing_observations(3000, seed=4)

    def lines_of_one_insert(capacity: int) -> int:
        rng = np.random.default_rng(5)
        buf = module.RankingBuffer(capacity, envs.CROSSING_OBS_DIM, COEFS)

        def random_episode(length: int = 324):
            start = int(rng.integers(0, len(obs) - length))
            return obs[start : start + length], rng.integers(0, NUM_ACTIONS, size=length)

        while len(buf) < capacity:
            buf.insert(*random_episode(), float(rng.uniform()))
        rows, actions = random_episode()
        lines = python_lines_executed(lambda: buf.insert(rows, actions, float(rng.uniform())))
        assert len(buf) == capacity
        return lines

    small, full = lines_of_one_insert(1_000), lines_of_one_insert(10_000)
    assert full < 2_000, full  # 324 observation ids, then numpy: not one line per row
    assert abs(full - small) <= 50, (small, full)


@by_name(RANKING_MODULES)
def test_imitation_loss_is_cross_entropy(module):
    torch.manual_seed(2)
    agent = module.Agent(obs_dim=6, num_actions=NUM_ACTIONS, feature_dim=16)
    obs, actions = torch.randn(10, 6), torch.randint(0, NUM_ACTIONS, (10,))
    loss = module.imitation_loss(agent, obs, actions)
    log_pi = torch.log_softmax(agent.actor(agent.encoder(obs)), dim=-1)
    hand = -sum(log_pi[i, actions[i]].item() for i in range(10)) / 10
    assert loss.shape == () and loss.item() == pytest.approx(hand, rel=1e-6)
    loss.backward()
    assert agent.encoder[0].weight.grad.abs().sum() > 0
    assert agent.critic.weight.grad is None or agent.critic.weight.grad.abs().sum() == 0


# ---------------------------------------------------------------------------------------------
# Forward model and DBC's losses (SPEC 8, section 4's loss)
# ---------------------------------------------------------------------------------------------


@by_name(MODEL_MODULES)
def test_transition_model_reads_a_one_hot_action(module):
    torch.manual_seed(3)
    model = module.TransitionModel(feature_dim=64, num_actions=NUM_ACTIONS, hidden_dim=512)
    assert [tuple(p.shape) for p in model.parameters()][:4] == [(512, 71), (512,), (512,), (512,)]
    assert [type(m).__name__ for m in model.net] == ["Linear", "LayerNorm", "ReLU", "Linear"]
    h, actions = torch.randn(5, 64), torch.tensor([0, 6, 3, 3, 1])
    out = model(h, actions)
    assert out.shape == (5, 64)
    onehot = torch.zeros(5, NUM_ACTIONS)
    onehot[torch.arange(5), actions] = 1.0
    torch.testing.assert_close(out, model.net(torch.cat([h, onehot], dim=1)))


def test_reward_decoder_shape():
    decoder = dbc_ppo_crossing.RewardDecoder(64, 512)
    assert [type(m).__name__ for m in decoder.net] == ["Linear", "LayerNorm", "ReLU", "Linear"]
    assert decoder(torch.randn(3, 64)).shape == (3, 1)


def test_bisimulation_loss_hand_value():
    """Pairs (0, 1) and (1, 0), gamma 0.5, Huber H (0.5 x^2 below 1, |x| - 0.5 above):
    target_k = H(0.5) + 0.5 H([-2, -0.5]) = 0.125 + 0.5 [1.5, 0.125] = [0.875, 0.1875]
    H(h_0 - h_1) = H([-0.5, -3]) = [0.125, 2.5]
    loss = mean([(0.125 - 0.875)^2, (2.5 - 0.1875)^2]) = (0.5625 + 5.34765625) / 2."""
    h = torch.tensor([[0.0, 0.0], [0.5, 3.0]], requires_grad=True)
    rewards = torch.tensor([[0.5], [0.0]])
    pred_next_h = torch.tensor([[0.0, 0.0], [2.0, 0.5]], requires_grad=True)
    perm = torch.tensor([1, 0])
    target = dbc_ppo_crossing.bisimulation_target(rewards, pred_next_h, 0.5, perm)
    torch.testing.assert_close(target.detach()[0], torch.tensor([0.875, 0.1875]))
    loss = dbc_ppo_crossing.bisimulation_loss(h, target, perm)
    assert loss.shape == ()
    assert loss.item() == pytest.approx((0.5625 + 5.34765625) / 2, rel=1e-6)
    loss.backward()
    assert pred_next_h.grad is None  # the target carries no gradient
    assert h.grad.abs().sum() > 0


def huber(x: torch.Tensor) -> torch.Tensor:
    """The Huber penalty with threshold 1, written from its definition."""
    return torch.where(x.abs() < 1, 0.5 * x**2, x.abs() - 0.5)


def model_batch(module, seed: int, batch: int = 8, feature_dim: int = 16):
    """An agent, a forward model, a minibatch (h a leaf with gradient in place of the PPO
    loss's phi(obs), actions, next observations) and a permutation."""
    torch.manual_seed(seed)
    agent = module.Agent(obs_dim=6, num_actions=NUM_ACTIONS, feature_dim=feature_dim)
    model = module.TransitionModel(feature_dim, NUM_ACTIONS, 32)
    mb = {
        "h": torch.randn(batch, feature_dim, requires_grad=True),
        "actions": torch.randint(0, NUM_ACTIONS, (batch,)),
        "next_obs": torch.randn(batch, 6),
    }
    return agent, model, mb, torch.randperm(batch)


def check_scalars_and_transition_loss(losses, keys, agent, model, mb) -> torch.Tensor:
    """The losses are the expected scalars; transition_loss is 0.5 mean (T(h, a) - phi(s'))^2."""
    assert set(losses) == keys
    assert all(v.shape == () and torch.isfinite(v) for v in losses.values())
    with torch.no_grad():
        next_h = agent.encoder(mb["next_obs"])
    pred = model(mb["h"], mb["actions"])
    torch.testing.assert_close(losses["transition_loss"], 0.5 * ((pred - next_h) ** 2).mean())
    return pred


def test_dbc_representation_losses_and_metric_diagnostics():
    agent, model, mb, perm = model_batch(dbc_ppo_crossing, seed=4)
    decoder, mb["rewards"] = dbc_ppo_crossing.RewardDecoder(16, 32), torch.rand(8, 1)
    args = (mb, agent, model, decoder, 0.99, perm)
    losses = dbc_ppo_crossing.representation_losses(*args)
    metric = dbc_ppo_crossing.metric_diagnostics(*args)
    keys = {"bisim_loss", "transition_loss", "reward_loss"}
    pred = check_scalars_and_transition_loss(losses, keys, agent, model, mb)
    h, r = mb["h"], mb["rewards"][:, 0]
    torch.testing.assert_close(losses["reward_loss"], ((decoder(pred)[:, 0] - r) ** 2).mean())
    with torch.no_grad():
        target = huber(r - r[perm])[:, None] + 0.99 * huber(pred - pred[perm])
        learned = huber(h - h[perm])
    torch.testing.assert_close(losses["bisim_loss"], ((learned - target) ** 2).mean())
    assert not any(v.requires_grad for v in metric.values())
    torch.testing.assert_close(metric["learned_distance"], learned.mean())
    torch.testing.assert_close(metric["target"], target.mean())
    torch.testing.assert_close(metric["reward_distance"], (r - r[perm]).abs().mean())
    torch.testing.assert_close(metric["embedding_std"], h.detach().std(0).mean())
    # The bisimulation loss trains the encoder's output, not the forward model.
    losses["bisim_loss"].backward()
    assert h.grad.abs().sum() > 0
    assert all(p.grad is None for p in model.parameters())


# ---------------------------------------------------------------------------------------------
# DeePS (SPEC 9)
# ---------------------------------------------------------------------------------------------

TV = deeps_ppo_crossing.policy_distance
LATENT_DISTANCE = deeps_ppo_crossing.latent_distance
EXPECTED_NEXT_DISTANCE = deeps_ppo_crossing.expected_next_distance


def test_policy_distance_is_total_variation():
    p = torch.tensor([[0.2, 0.3, 0.5], [1.0, 0.0, 0.0]])
    q = torch.tensor([[0.5, 0.3, 0.2], [0.0, 0.0, 1.0]])
    torch.testing.assert_close(TV(p, q), torch.tensor([0.3, 1.0]))  # hand: 0.5 (0.3 + 0 + 0.3)
    torch.testing.assert_close(TV(q, p), TV(p, q))
    torch.testing.assert_close(TV(p, p), torch.zeros(2))
    random = torch.softmax(torch.randn(100, NUM_ACTIONS), dim=-1)
    distances = TV(random, random.flip(0))
    assert distances.shape == (100,) and torch.all((distances >= 0) & (distances <= 1))


def test_latent_distance():
    u, v = torch.tensor([[0.0, 1.0, -1.0]]), torch.tensor([[0.5, -1.0, -1.0]])
    torch.testing.assert_close(LATENT_DISTANCE(u, v), torch.tensor([2.5 / 3]))


# (B=2, A=2, K=2): batch 0 mixes actions, batch 1 is one-hot on both sides.
PROBS_I = torch.tensor([[0.25, 0.75], [1.0, 0.0]])
PROBS_J = torch.tensor([[0.5, 0.5], [0.0, 1.0]])
NEXT_Z_I = torch.tensor([[[0.0, 0.0], [1.0, 1.0]], [[0.5, -0.5], [2.0, 2.0]]])
NEXT_Z_J = torch.tensor([[[0.0, 1.0], [2.0, 2.0]], [[3.0, 3.0], [0.5, 0.5]]])


def test_expected_next_distance_hand_value():
    """Batch 0: d(z'_0, w'_0) = 0.5, d(z'_0, w'_1) = 2, d(z'_1, w'_0) = 0.5, d(z'_1, w'_1) = 1;
    W = .25*.5*.5 + .25*.5*2 + .75*.5*.5 + .75*.5*1 = 0.875.
    Batch 1 (one-hot): W = d(z'_{1,0}, w'_{1,1}) = mean(|0.5-0.5|, |-0.5-0.5|) = 0.5."""
    w = EXPECTED_NEXT_DISTANCE(PROBS_I, PROBS_J, NEXT_Z_I, NEXT_Z_J)
    torch.testing.assert_close(w, torch.tensor([0.875, 0.5]))
    # Not the distance of the policy-weighted means (SPEC 9's Decision): 0.5 for batch 0.
    mean_i = (PROBS_I[:, :, None] * NEXT_Z_I).sum(1)
    mean_j = (PROBS_J[:, :, None] * NEXT_Z_J).sum(1)
    assert float(LATENT_DISTANCE(mean_i, mean_j)[0]) == pytest.approx(0.5)


def test_expected_next_distance_with_one_hot_policies_is_the_plain_distance():
    torch.manual_seed(5)
    a_i, a_j = torch.randint(0, NUM_ACTIONS, (6,)), torch.randint(0, NUM_ACTIONS, (6,))
    next_z_i, next_z_j = torch.randn(6, NUM_ACTIONS, 4), torch.randn(6, NUM_ACTIONS, 4)
    onehot_i, onehot_j = F.one_hot(a_i, NUM_ACTIONS).float(), F.one_hot(a_j, NUM_ACTIONS).float()
    rows = torch.arange(6)
    torch.testing.assert_close(
        EXPECTED_NEXT_DISTANCE(onehot_i, onehot_j, next_z_i, next_z_j),
        LATENT_DISTANCE(next_z_i[rows, a_i], next_z_j[rows, a_j]),
    )


def test_projection_is_tanh_of_layer_norm():
    projection = deeps_ppo_crossing.Projection(64, 32)
    assert [type(m).__name__ for m in projection.net] == ["Linear", "LayerNorm", "Tanh"]
    h = 50 * torch.randn(20, 64)
    z = projection(h)
    assert z.shape == (20, 32)
    linear, norm, _ = projection.net
    torch.testing.assert_close(
        z, torch.tanh(F.layer_norm(linear(h), (32,), norm.weight, norm.bias))
    )


def test_next_latents_project_each_action():
    torch.manual_seed(6)
    model = deeps_ppo_crossing.TransitionModel(16, NUM_ACTIONS, 32)
    projection = deeps_ppo_crossing.Projection(16, 8)
    h = torch.randn(3, 16)
    next_z = deeps_ppo_crossing.next_latents(model, projection, h)
    assert next_z.shape == (3, NUM_ACTIONS, 8)
    for a in range(NUM_ACTIONS):
        torch.testing.assert_close(
            next_z[:, a], projection(model(h, torch.full((3,), a, dtype=torch.long)))
        )


def test_deeps_loss_hand_value_and_stopped_target():
    """Pairs (0, 1), (1, 0), gamma 0.5, probs [[.25, .75], [1, 0]]:
    d(z_0, z_1) = mean(1, 0.5) = 0.75;  D = 0.5 (0.75 + 0.75) = 0.75;
    W = .25 d([0,0], [.5,-.5]) + .75 d([1,1], [.5,-.5]) = .25*.5 + .75*1 = 0.875 (both pairs);
    target = 0.5*0.75 + 0.5*0.875 = 0.8125;  loss = (0.75 - 0.8125)^2 = 0.00390625."""
    z = torch.tensor([[0.0, 0.0], [1.0, 0.5]], requires_grad=True)
    next_z = NEXT_Z_I.clone().requires_grad_(True)
    probs = PROBS_I.clone().requires_grad_(True)
    perm = torch.tensor([1, 0])
    target = deeps_ppo_crossing.deeps_target(probs, next_z, 0.5, perm)
    torch.testing.assert_close(target.detach(), torch.tensor([0.8125, 0.8125]))
    loss = deeps_ppo_crossing.deeps_loss(z, target, perm)
    assert loss.shape == ()
    assert loss.item() == pytest.approx(0.00390625, rel=1e-6)
    loss.backward()
    assert next_z.grad is None and probs.grad is None  # no gradient through the target
    z_const = z.detach().clone().requires_grad_(True)
    ((LATENT_DISTANCE(z_const, z_const[perm]) - 0.8125) ** 2).mean().backward()
    torch.testing.assert_close(z.grad, z_const.grad)


@pytest.mark.parametrize("aggregating", [False, True])
def test_deeps_representation_losses_and_metric_diagnostics(aggregating):
    agent, model, mb, perm = model_batch(deeps_ppo_crossing, seed=7)
    projection = deeps_ppo_crossing.Projection(16, 8)
    args = (mb, agent, model, projection, 0.99, perm, aggregating)
    losses = deeps_ppo_crossing.representation_losses(*args)
    metric = deeps_ppo_crossing.metric_diagnostics(*args)
    keys = {"transition_loss"} | ({"deeps_loss"} if aggregating else set())
    check_scalars_and_transition_loss(losses, keys, agent, model, mb)
    h = mb["h"]
    assert not any(v.requires_grad for v in metric.values())
    with torch.no_grad():
        probs = torch.softmax(agent.actor(h), dim=-1)  # the policy at h
        tv = 0.5 * (probs - probs[perm]).abs().sum(1)
        z = projection(h)
        learned = (z - z[perm]).abs().mean(1)
    torch.testing.assert_close(metric["policy_distance"], tv.mean())
    torch.testing.assert_close(metric["learned_distance"], learned.mean())
    torch.testing.assert_close(metric["embedding_std"], z.std(0).mean())
    with torch.no_grad():
        pred_z = projection(model(h, mb["actions"]))  # T's next state for the taken action
        observed_z = projection(agent.encoder(mb["next_obs"]))
    for name, next_z in (("predicted", pred_z), ("observed", observed_z)):
        reference = (next_z - next_z[perm]).abs().mean(1).mean()
        torch.testing.assert_close(metric[f"{name}_next_distance"], reference)
    assert ("target" in metric) == aggregating
    if aggregating:
        with torch.no_grad():
            next_z = torch.stack(
                [
                    projection(model(h, torch.full((8,), a, dtype=torch.long)))
                    for a in range(NUM_ACTIONS)
                ],
                1,
            )
            pair = (next_z[:, :, None, :] - next_z[perm][:, None, :, :]).abs().mean(-1)
            w = (probs[:, :, None] * probs[perm][:, None, :] * pair).sum((1, 2))
            target = 0.01 * tv + 0.99 * w
        torch.testing.assert_close(metric["target"], target.mean())
        torch.testing.assert_close(losses["deeps_loss"], ((learned - target) ** 2).mean())
        # The DeePS loss trains encoder output and projection, not the forward model or policy.
        losses["deeps_loss"].backward()
        assert h.grad.abs().sum() > 0
        assert projection.net[0].weight.grad.abs().sum() > 0
        assert all(p.grad is None for p in (*model.parameters(), *agent.parameters()))


def test_deeps_target_nets_compute_the_next_states():
    """--deeps-target-tau < 1: W reads the copies of T and psi; the learned distance, the
    forward-model loss and the gradients stay with the online networks."""
    agent, model, mb, perm = model_batch(deeps_ppo_crossing, seed=7)
    projection = deeps_ppo_crossing.Projection(16, 8)
    target_model, target_projection = copy.deepcopy(model), copy.deepcopy(projection)
    with torch.no_grad():
        for p in (*target_model.parameters(), *target_projection.parameters()):
            p.add_(0.3 * torch.randn_like(p))
    args = (mb, agent, model, projection, 0.99, perm, True)
    copies = (target_model, target_projection)
    losses = deeps_ppo_crossing.representation_losses(*args, copies)
    metric = deeps_ppo_crossing.metric_diagnostics(*args, copies)
    online = deeps_ppo_crossing.representation_losses(*args)
    h = mb["h"]
    with torch.no_grad():
        probs = torch.softmax(agent.actor(h), dim=-1)
        actions = [torch.full((8,), a, dtype=torch.long) for a in range(NUM_ACTIONS)]
        next_z = torch.stack([target_projection(target_model(h, a)) for a in actions], 1)
        pair = (next_z[:, :, None, :] - next_z[perm][:, None, :, :]).abs().mean(-1)
        w = (probs[:, :, None] * probs[perm][:, None, :] * pair).sum((1, 2))
        target = 0.01 * 0.5 * (probs - probs[perm]).abs().sum(1) + 0.99 * w
        z = projection(h)
        learned = (z - z[perm]).abs().mean(1)
    torch.testing.assert_close(metric["target"], target.mean())
    torch.testing.assert_close(losses["deeps_loss"], ((learned - target) ** 2).mean())
    assert not torch.equal(losses["deeps_loss"], online["deeps_loss"])
    torch.testing.assert_close(losses["transition_loss"], online["transition_loss"])
    (losses["deeps_loss"] + losses["transition_loss"]).backward()
    assert all(
        p.grad is None for p in (*target_model.parameters(), *target_projection.parameters())
    )
    assert projection.net[0].weight.grad.abs().sum() > 0


def test_crossing_soft_update_is_polyak_averaging():
    online, target = deeps_ppo_crossing.Projection(16, 8), deeps_ppo_crossing.Projection(16, 8)
    before = [p.detach().clone() for p in target.parameters()]
    online_before = [p.detach().clone() for p in online.parameters()]
    deeps_ppo_crossing.soft_update(online, target, 0.25)
    for p, tp, old in zip(online.parameters(), target.parameters(), before):
        torch.testing.assert_close(tp, 0.25 * p + 0.75 * old)
    for p, old in zip(online.parameters(), online_before):
        assert torch.equal(p, old)


def test_deeps_observed_next_states_target():
    """--deeps-next-states observed: W is d(psi(phi(s'_i)), psi(phi(s'_j))) of the observed next
    states; T is not in the target (changing it leaves the DeePS loss as it is)."""
    agent, model, mb, perm = model_batch(deeps_ppo_crossing, seed=7)
    projection = deeps_ppo_crossing.Projection(16, 8)
    args = (mb, agent, model, projection, 0.99, perm, True)
    losses = deeps_ppo_crossing.representation_losses(*args, None, True)
    metric = deeps_ppo_crossing.metric_diagnostics(*args, None, True)
    h = mb["h"]
    with torch.no_grad():
        probs = torch.softmax(agent.actor(h), dim=-1)
        tv = 0.5 * (probs - probs[perm]).abs().sum(1)
        next_z = projection(agent.encoder(mb["next_obs"]))
        target = 0.01 * tv + 0.99 * (next_z - next_z[perm]).abs().mean(1)
        z = projection(h)
        learned = (z - z[perm]).abs().mean(1)
    torch.testing.assert_close(metric["target"], target.mean())
    torch.testing.assert_close(losses["deeps_loss"], ((learned - target) ** 2).mean())
    other_model = copy.deepcopy(model)
    with torch.no_grad():
        for p in other_model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    other = deeps_ppo_crossing.representation_losses(
        mb, agent, other_model, projection, 0.99, perm, True, None, True
    )
    torch.testing.assert_close(other["deeps_loss"], losses["deeps_loss"])
    model_target = deeps_ppo_crossing.representation_losses(*args)
    assert not torch.equal(model_target["deeps_loss"], losses["deeps_loss"])
