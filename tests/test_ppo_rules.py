"""The PPO family's update rules (SPEC 6 and 7) against computations written here from the
formulas: the clipped surrogate, the clipped value loss, advantage normalization and the
entropy bonus on one minibatch, and, through the scripts' own loops, one whole iteration
(GAE over episode ends, shuffled minibatches, gradient clipping, Adam, and RAPID's imitation
steps) replayed by hand from the seed and compared parameter by parameter."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from _crossing_helpers import NUM_ACTIONS, PPO, RAPID, CycleEnv
from conftest import run_in_process

import envs
import ppo_crossing
import rapid_ppo

torch.set_num_threads(1)

MODULES = {PPO: ppo_crossing, RAPID: rapid_ppo}
OBS, HIDDEN, BATCH = 6, 16, 64


def by_script(scripts=MODULES):
    return pytest.mark.parametrize("script", list(scripts))


def hand_ppo_loss(agent, obs, actions, old_logp, adv, returns, old_values, args):
    """SPEC 6 in its textbook form: -min(A r, A clip(r)), 0.5 max of the two squared value
    errors, minus the entropy bonus."""
    log_pi = torch.log_softmax(agent.actor(agent.encoder(obs)), dim=-1)
    ratio = torch.exp(log_pi[torch.arange(len(actions)), actions] - old_logp)
    if args.norm_adv:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    eps = args.clip_coef
    policy = -torch.min(adv * ratio, adv * ratio.clamp(1 - eps, 1 + eps)).mean()
    v = agent.critic(agent.encoder(obs))[:, 0]
    if args.clip_vloss:
        v_clipped = old_values + (v - old_values).clamp(-eps, eps)
        value = 0.5 * torch.max((v - returns) ** 2, (v_clipped - returns) ** 2).mean()
    else:
        value = 0.5 * ((v - returns) ** 2).mean()
    entropy = -(log_pi.exp() * log_pi).sum(dim=-1).mean()
    loss = policy - args.ent_coef * entropy + args.vf_coef * value
    return loss, {"policy_loss": policy, "value_loss": value, "entropy": entropy}, ratio


def minibatch(module, seed: int = 0):
    """An agent with a peaked policy and a minibatch whose old log-probabilities and values
    put rows on both sides of both clips, for both signs of the advantage."""
    torch.manual_seed(seed)
    agent = module.Agent(OBS, NUM_ACTIONS, HIDDEN)
    with torch.no_grad():
        agent.actor.weight.mul_(100.0)
    obs, actions = torch.randn(BATCH, OBS), torch.randint(0, NUM_ACTIONS, (BATCH,))
    with torch.no_grad():
        _, logp, _, value, _ = agent.get_action_and_value(obs, actions)
    offsets = torch.linspace(-0.45, 0.6, BATCH)[torch.randperm(BATCH)]  # mean log r != 0
    return agent, {
        "obs": obs,
        "actions": actions,
        "logprobs": logp + offsets,
        "advantages": 3.0 * torch.randn(BATCH) + 2.0,
        "returns": value[:, 0] + torch.randn(BATCH),
        "values": value[:, 0] + offsets.flip(0),
    }


ARGS_CASES = {
    "default": {},
    "no-norm-adv": {"norm_adv": False},
    "no-clip-vloss": {"clip_vloss": False},
    "coefs": {"clip_coef": 0.3, "ent_coef": 0.5, "vf_coef": 2.0},
}


@by_script()
@pytest.mark.parametrize("case", ARGS_CASES)
def test_ppo_loss_terms_and_gradient(script, case):
    module = MODULES[script]
    args = replace(module.Args(), **ARGS_CASES[case])
    agent, mb = minibatch(module)
    keys = ("obs", "actions", "logprobs", "advantages", "returns", "values")
    loss, stats, h = module.ppo_loss(agent, *(mb[k] for k in keys), args)
    expected, terms, ratio = hand_ppo_loss(agent, *(mb[k] for k in keys), args)
    eps, adv = args.clip_coef, mb["advantages"]
    # The batch reaches every branch: both clips, each on both sides, both signs of A.
    for side in (ratio > 1 + eps, ratio < 1 - eps):
        assert (side & (adv > 0)).any() and (side & (adv < 0)).any()
    assert loss.shape == () and set(stats) >= {*terms, "approx_kl", "old_approx_kl", "clipfrac"}
    torch.testing.assert_close(loss, expected)
    for name, value in terms.items():
        torch.testing.assert_close(stats[name], value, msg=name)
    log_ratio = ratio.log().detach()
    torch.testing.assert_close(stats["old_approx_kl"], -log_ratio.mean())
    torch.testing.assert_close(stats["approx_kl"], (log_ratio.exp() - 1 - log_ratio).mean())
    torch.testing.assert_close(stats["clipfrac"], ((ratio - 1).abs() > eps).float().mean())
    assert not any(stats[k].requires_grad for k in ("approx_kl", "old_approx_kl", "clipfrac"))
    torch.testing.assert_close(h, agent.encoder(mb["obs"]))
    params = list(agent.parameters())
    got = torch.autograd.grad(loss, params, retain_graph=True)
    for g, e in zip(got, torch.autograd.grad(expected, params), strict=True):
        torch.testing.assert_close(g, e)


# ---------------------------------------------------------------------------------------------
# One iteration of the loop, replayed by hand
# ---------------------------------------------------------------------------------------------

LOOP = {"steps": 64, "minibatches": 2, "epochs": 2, "lr": 0.01, "max_grad_norm": 0.1}
RANKING = {"imitation_steps": 2, "imitation_batch": 16}


def hand_gae(rewards, values, ends, next_value, gamma, lam):
    """A_t = delta_t + gamma lam (1 - end_t) A_{t+1}, delta_t = r_t + gamma (1 - end_t) V_{t+1} - V_t."""
    advantages, running = torch.zeros_like(rewards), torch.zeros_like(next_value)
    following = next_value
    for t in range(len(rewards) - 1, -1, -1):
        keep = 1.0 - ends[t]
        running = rewards[t] + gamma * keep * following - values[t] + gamma * lam * keep * running
        advantages[t], following = running, values[t]
    return advantages


def clip_gradients(params, max_norm: float) -> float:
    """Scales all gradients by min(1, max_norm / (total L2 norm + 1e-6)); returns the norm."""
    total = math.sqrt(sum(float((p.grad**2).sum()) for p in params))
    with torch.no_grad():
        for p in params:
            p.grad.mul_(min(1.0, max_norm / (total + 1e-6)))
    return total


def replay_iteration(module, ns) -> tuple[torch.nn.Module, list[float]]:
    """The agent from the seed, then SPEC 6's update of the stored rollout: GAE, 2 epochs of 2
    shuffled minibatches (np.random, seeded), each step clipped to norm 0.1, one Adam (eps 1e-5);
    then, for RAPID, 2 imitation steps per finished episode on rows drawn from the buffer."""
    args = ns["args"]
    torch.manual_seed(args.seed)
    agent = module.Agent(envs.CROSSING_OBS_DIM, NUM_ACTIONS, args.hidden_dim)
    obs, actions = ns["obs"][:, 0], ns["actions"][:, 0]
    with torch.no_grad():  # the replica collected this rollout
        torch.testing.assert_close(agent.get_value(obs)[:, 0], ns["values"][:, 0])
        log_pi = torch.log_softmax(agent.actor(agent.encoder(obs)), dim=-1)
        torch.testing.assert_close(
            log_pi[torch.arange(len(actions)), actions], ns["logprobs"][:, 0]
        )
        next_value = agent.get_value(ns["next_obs"])[:, 0]
    values = ns["values"][:, 0]
    advantages = hand_gae(
        ns["rewards"][:, 0], values, ns["episode_ends"][:, 0], next_value[0], args.gamma, 0.95
    )
    returns = advantages + values
    optimizer = torch.optim.Adam(agent.parameters(), lr=LOOP["lr"], eps=1e-5)
    np.random.seed(args.seed)
    order, norms, size = np.arange(LOOP["steps"]), [], LOOP["steps"] // LOOP["minibatches"]
    for _ in range(LOOP["epochs"]):
        np.random.shuffle(order)
        for start in range(0, LOOP["steps"], size):
            i = torch.as_tensor(order[start : start + size])
            mb = (obs[i], actions[i], ns["logprobs"][i, 0], advantages[i], returns[i], values[i])
            loss, _, _ = hand_ppo_loss(agent, *mb, args)
            optimizer.zero_grad()
            loss.backward()
            norms.append(clip_gradients(list(agent.parameters()), LOOP["max_grad_norm"]))
            optimizer.step()
    if module is rapid_ppo:
        buffer = ns["ranking_buffer"]
        rng = np.random.default_rng(args.seed)
        for _ in range(RANKING["imitation_steps"] * buffer.num_episodes):
            rows = rng.integers(0, len(buffer), size=RANKING["imitation_batch"])
            rows_obs, rows_actions = torch.as_tensor(buffer.obs[rows]), buffer.actions[rows]
            log_pi = torch.log_softmax(agent.actor(agent.encoder(rows_obs)), dim=-1)
            loss = -log_pi[torch.arange(len(rows)), torch.as_tensor(rows_actions)].mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    return agent, norms


@by_script()
def test_one_iteration_of_the_loop_matches_the_update(script, tmp_path, monkeypatch):
    """On 5-step episodes truncated by a time limit (reward 0.75, bootstrapped), so the rollout
    holds 12 episode ends and RAPID imitates 12 finished episodes."""
    monkeypatch.setattr(
        envs, "make_crossing", lambda layouts=envs.TRAIN_LAYOUTS: CycleEnv(5, 0.75, "truncated")
    )
    argv = [
        *("--total-timesteps", "64", "--num-steps", "64", "--num-minibatches", "2"),
        *("--update-epochs", "2", "--learning-rate", "0.01", "--max-grad-norm", "0.1"),
        *("--eval-frequency", "64", "--eval-episodes-per-layout", "1", "--no-progress-bar"),
        *("--run-dir", str(tmp_path), "--run-name", "r"),
    ]
    if script == RAPID:
        argv += ["--imitation-steps", "2", "--imitation-batch-size", "16"]
    ns = run_in_process(script, argv)
    agent, norms = replay_iteration(MODULES[script], ns)
    assert ns["episode_ends"].sum() == 12
    assert min(norms) > LOOP["max_grad_norm"]  # every step is clipped
    if script == RAPID:
        assert ns["ranking_buffer"].num_episodes == 12
    for (key, got), want in zip(ns["agent"].state_dict().items(), agent.state_dict().values()):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6, msg=key)
