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
from _crossing_helpers import DBC, DEEPS, NUM_ACTIONS, PPO, RAPID, CycleEnv
from conftest import run_in_process

import dbc_ppo_crossing
import deeps_ppo_crossing
import envs
import ppo_crossing
import rapid_ppo

torch.set_num_threads(1)

MODULES = {PPO: ppo_crossing, RAPID: rapid_ppo, DBC: dbc_ppo_crossing, DEEPS: deeps_ppo_crossing}
OBS, FEATURES, BATCH = 6, 16, 64


def value_of(agent, x):
    """V(x) = critic(phi(x)), the agent's value head on its encoder."""
    return agent.critic(agent.encoder(x))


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
    agent = module.Agent(OBS, NUM_ACTIONS, FEATURES)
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
    """A_t = delta_t + gamma lam (1 - end_t) A_{t+1},
    delta_t = r_t + gamma (1 - end_t) V_{t+1} - V_t."""
    advantages, running = torch.zeros_like(rewards), torch.zeros_like(next_value)
    following = next_value
    for t in range(len(rewards) - 1, -1, -1):
        keep = 1.0 - ends[t]
        running = rewards[t] + gamma * keep * following - values[t] + gamma * lam * keep * running
        advantages[t], following = running, values[t]
    return advantages


def clip_gradients(params, max_norm: float) -> float:
    """Scales all gradients by min(1, max_norm / (total L2 norm + 1e-6)); returns the norm."""
    params = [p for p in params if p.grad is not None]  # psi before DeePS's switch
    total = math.sqrt(sum(float((p.grad**2).sum()) for p in params))
    with torch.no_grad():
        for p in params:
            p.grad.mul_(min(1.0, max_norm / (total + 1e-6)))
    return total


def huber(x: torch.Tensor) -> torch.Tensor:
    return torch.where(x.abs() < 1, 0.5 * x**2, x.abs() - 0.5)


def dbc_terms(agent, nets, mb, args, perm, aggregating=False) -> torch.Tensor:
    """SPEC 8 (section 4's losses on the minibatch): bisimulation (Huber form, target without
    gradient), forward model to phi(s') without gradient, reward decoder on T's output."""
    h = agent.encoder(mb["obs"])
    with torch.no_grad():
        next_h = agent.encoder(mb["next_obs"])
    pred, r = nets["transition_model"](h, mb["actions"]), mb["env_rewards"]
    fixed = pred.detach()
    target = huber(r - r[perm])[:, None] + args.gamma * huber(fixed - fixed[perm])
    bisim = ((huber(h - h[perm]) - target) ** 2).mean()
    model = 0.5 * ((pred - next_h) ** 2).mean()
    reward = ((nets["reward_decoder"](pred)[:, 0] - r) ** 2).mean()
    return args.bisim_coef * bisim + args.transition_coef * model + args.reward_coef * reward


def deeps_terms(agent, nets, mb, args, perm, aggregating) -> torch.Tensor:
    """SPEC 9: the forward model always; once aggregating, the DeePS loss with target
    (1 - gamma) TV(pi_i, pi_j) + gamma sum_ab pi_i(a) pi_j(b) d(psi(T(h_i, a)), psi(T(h_j, b)))."""
    h, model, psi = agent.encoder(mb["obs"]), nets["transition_model"], nets["projection"]
    with torch.no_grad():
        next_h = agent.encoder(mb["next_obs"])
    loss = args.transition_coef * 0.5 * ((model(h, mb["actions"]) - next_h) ** 2).mean()
    if aggregating:
        with torch.no_grad():
            pi = torch.softmax(agent.actor(h), dim=-1)
            every = [torch.full((len(h),), a, dtype=torch.long) for a in range(NUM_ACTIONS)]
            next_z = torch.stack([psi(model(h, a)) for a in every], dim=1)  # (B, A, K)
            pairs = (next_z[:, :, None] - next_z[perm][:, None, :]).abs().mean(-1)  # (B, A, A)
            w = (pi[:, :, None] * pi[perm][:, None, :] * pairs).sum(dim=(1, 2))
            tv = 0.5 * (pi - pi[perm]).abs().sum(dim=1)
            target = (1 - args.gamma) * tv + args.gamma * w
        z = psi(h)
        loss = loss + args.deeps_coef * (((z - z[perm]).abs().mean(1) - target) ** 2).mean()
    return loss


# Per script: the networks built after the agent (in the script's order) and the loss terms
# added to PPO's on each minibatch.
METHODS = {
    DBC: (("transition_model", "reward_decoder"), dbc_terms),
    DEEPS: (("transition_model", "projection"), deeps_terms),
}


def method_networks(module, script: str, args) -> dict:
    built = {
        "transition_model": lambda: module.TransitionModel(args.feature_dim, NUM_ACTIONS, 8),
        "reward_decoder": lambda: module.RewardDecoder(args.feature_dim, 8),
        "projection": lambda: module.Projection(args.feature_dim, args.projection_dim),
    }
    return {name: built[name]() for name in METHODS[script][0]} if script in METHODS else {}


def replay_iteration(module, script: str, ns) -> tuple[dict, list[float]]:
    """The networks from the seed, the rollout's draws (one uniform per sampled action, checked
    against the stored actions), then SPEC 6's update of the stored rollout: GAE, 2 epochs of 2
    shuffled minibatches (np.random, seeded), the method's terms (pairs from torch.randperm),
    each step clipped to norm 0.1 over every trained parameter, one Adam (eps 1e-5); then, for
    RAPID and DeePS before its switch, 2 imitation steps per finished episode on rows drawn
    from the buffer with its own generator, unclipped."""
    args = ns["args"]
    torch.manual_seed(args.seed)
    agent = module.Agent(envs.CROSSING_OBS_DIM, NUM_ACTIONS, args.feature_dim)
    nets = method_networks(module, script, args)
    # The rollout's numpy storage, one env: (T, ...) tensors.
    obs, actions = torch.as_tensor(ns["obs"][:, 0]), torch.as_tensor(ns["actions"][:, 0])
    stored_values, logprobs = torch.as_tensor(ns["values"][:, 0]), ns["b_logprobs"]
    with torch.no_grad():  # the replica collected this rollout
        torch.testing.assert_close(value_of(agent, obs)[:, 0], stored_values)
        log_pi = torch.log_softmax(agent.actor(agent.encoder(obs)), dim=-1)
        rows = torch.arange(len(actions))
        torch.testing.assert_close(log_pi[rows, actions], logprobs)
        cdf = log_pi.exp().cumsum(dim=-1)
        uniform = torch.cat([torch.rand(1, 1) for _ in range(len(actions))]) * cdf[:, -1:]
        assert torch.equal((cdf < uniform).sum(dim=-1), actions)
        next_value = value_of(agent, torch.as_tensor(ns["next_obs"]))[:, 0]
    values = stored_values
    rewards, ends = torch.as_tensor(ns["rewards"][:, 0]), torch.as_tensor(ns["episode_ends"][:, 0])
    advantages = hand_gae(rewards, values, ends, next_value[0], args.gamma, 0.95)
    returns = advantages + values
    params = [*agent.parameters(), *(p for net in nets.values() for p in net.parameters())]
    optimizer = torch.optim.Adam(params, lr=LOOP["lr"], eps=1e-5)
    aggregating = getattr(args, "aggregation_start", math.inf) == 0
    np.random.seed(args.seed)
    order, norms, size = np.arange(LOOP["steps"]), [], LOOP["steps"] // LOOP["minibatches"]
    for _ in range(LOOP["epochs"]):
        np.random.shuffle(order)
        for start in range(0, LOOP["steps"], size):
            i = torch.as_tensor(order[start : start + size])
            mb = (obs[i], actions[i], logprobs[i], advantages[i], returns[i], values[i])
            loss, _, _ = hand_ppo_loss(agent, *mb, args)
            if script in METHODS:
                stored = {
                    "obs": obs[i],
                    "actions": actions[i],
                    "next_obs": torch.as_tensor(ns["next_obs_buf"][:, 0])[i],
                }
                if script == DBC:
                    stored["env_rewards"] = torch.as_tensor(ns["env_rewards"][:, 0])[i]
                perm = torch.randperm(size)
                loss = loss + METHODS[script][1](agent, nets, stored, args, perm, aggregating)
            optimizer.zero_grad()
            loss.backward()
            norms.append(clip_gradients(params, LOOP["max_grad_norm"]))
            optimizer.step()
    if script in (RAPID, DEEPS) and not aggregating:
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
    return {"agent": agent, **nets}, norms


# (script, extra flags): DeePS once before its switch (RAPID's imitation) and once after it.
LOOP_CONFIGS = {
    "ppo_crossing": (PPO, []),
    "rapid_ppo": (RAPID, []),
    "dbc_ppo_crossing": (
        DBC,
        ["--bisim-coef", "0.7", "--transition-coef", "0.6", "--reward-coef", "0.4"],
    ),
    "deeps_ppo_crossing-ranking": (DEEPS, ["--transition-coef", "0.6"]),
    "deeps_ppo_crossing-aggregating": (
        DEEPS,
        ["--aggregation-start", "0", "--transition-coef", "0.6", "--deeps-coef", "0.8"],
    ),
}


@pytest.mark.parametrize("config", LOOP_CONFIGS)
def test_one_iteration_of_the_loop_matches_the_update(config, tmp_path, monkeypatch):
    """On 5-step episodes truncated by a time limit (reward 0.75, bootstrapped), so the rollout
    holds 12 episode ends and RAPID (and DeePS before its switch) imitates 12 episodes."""
    script, extra = LOOP_CONFIGS[config]
    monkeypatch.setattr(
        envs,
        "make_crossing",
        lambda layouts=envs.TRAIN_LAYOUTS, **_: CycleEnv(5, 0.75, "truncated"),
    )
    argv = [
        *("--total-timesteps", "64", "--num-steps", "64", "--num-minibatches", "2"),
        *("--update-epochs", "2", "--learning-rate", "0.01", "--max-grad-norm", "0.1"),
        *("--eval-frequency", "64", "--eval-episodes", "1", "--no-progress-bar"),
        *("--run-dir", str(tmp_path), "--run-name", "r", *extra),
    ]
    if script in (RAPID, DEEPS):
        argv += ["--imitation-steps", "2", "--imitation-batch-size", "16"]
    if script in METHODS:
        argv += ["--transition-hidden-dim", "8"]
    ns = run_in_process(script, argv)
    nets, norms = replay_iteration(MODULES[script], script, ns)
    assert ns["episode_ends"].sum() == 12
    assert min(norms) > LOOP["max_grad_norm"]  # every step is clipped
    if script in (RAPID, DEEPS):  # DeePS ranks no episode after its switch
        assert ns["ranking_buffer"].num_episodes == (0 if config.endswith("aggregating") else 12)
    for name, net in nets.items():
        for (key, got), want in zip(ns[name].state_dict().items(), net.state_dict().values()):
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6, msg=f"{name}.{key}")
