"""PPO + Deep Bisimulation for Control (DBC) on MiniGrid simple crossing or any MiniGrid env.

Paper: "Deep Policy Similarities" (DeePS), section "Crossing environment" (Table 5, DBC row).
This script adds to `ppo_crossing.py` DBC's forward model T(h, onehot a), reward decoder and
bisimulation loss (Zhang et al. 2021) on each PPO minibatch, with its logged actions, so the
shared encoder phi groups states by reward-based bisimulation. One optimizer for everything.
Spec: SPEC.md sections 1, 2.2, 4, 6 and 8.

Run:
    python dbc_ppo_crossing.py --seed 1
    python dbc_ppo_crossing.py --total-timesteps 200000 --num-envs 4
    python dbc_ppo_crossing.py --env-id MiniGrid-Empty-5x5-v0 --total-timesteps 20000
    python dbc_ppo_crossing.py --eval-model runs/RUN/model.pt --capture-video
    tensorboard --logdir runs
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import random
import signal
import subprocess
import sys
import time
from collections import defaultdict, deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

import envs


@dataclass
class Args:
    # Run (the same in every script)
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (prefix of the run folder)"""
    seed: int = 1
    """seed of the experiment (python, numpy, torch, the envs), 0 .. 999"""
    torch_deterministic: bool = True
    """use deterministic algorithms (and `torch.backends.cudnn.deterministic=True`)"""
    cuda: bool = True
    """use a GPU when one is present"""
    track: bool = False
    """log the run to Weights & Biases (`pip install wandb`)"""
    wandb_project_name: str = "deeps"
    """the Weights & Biases project"""
    wandb_entity: Optional[str] = None
    """the Weights & Biases entity (team); none: your default"""
    capture_video: bool = False
    """record one more episode at every evaluation as a video into the run folder's videos/"""
    save_model: bool = False
    """save the networks and the flags into the run folder's model.pt"""
    eval_model: str = ""
    """a model.pt to evaluate (and with --capture-video record) instead of training"""
    run_dir: str = "runs"
    """folder that receives the run folder (TensorBoard events, summary.json, models)"""
    run_name: str = ""
    """name of the run folder (empty: `<env>__<exp_name>__<seed>__<unix time>`)"""
    progress_bar: bool = True
    """show a progress bar when stderr is a terminal"""
    torch_threads: int = 0
    """CPU threads of torch; 0: OMP_NUM_THREADS if set, else 1 (small MLPs gain nothing from more)"""

    # Environment (SPEC 2.2)
    env_id: str = envs.CROSSING_ID
    """the env: the paper's simple crossing, or any MiniGrid env (its 147-value view)"""

    # Algorithm (SPEC 6)
    total_timesteps: int = 1_500_000
    """total environment steps (over all envs)"""
    learning_rate: float = 1e-4
    """Adam learning rate (constant)"""
    num_envs: int = 1
    """number of parallel training envs"""
    num_steps: int = 128
    """steps per env in each rollout"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """lambda of generalized advantage estimation"""
    num_minibatches: int = 4
    """minibatches per epoch"""
    update_epochs: int = 4
    """epochs over each rollout"""
    norm_adv: bool = True
    """normalize the advantages per minibatch"""
    clip_coef: float = 0.2
    """surrogate clipping coefficient"""
    clip_vloss: bool = True
    """clip the value loss like the policy (CleanRL)"""
    ent_coef: float = 0.01
    """entropy bonus coefficient"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """gradient clipping norm of the PPO update"""
    feature_dim: int = 64
    """width of the two tanh layers of the encoder phi"""
    train_return_window: int = 100
    """charts/train_return is the mean return of this many last training episodes"""
    eval_frequency: int = 50_000
    """evaluate on the test layouts every this many steps (and at the end)"""
    eval_episodes: int = 10
    """test episodes per test layout (another env: test episodes), all run as one batched vector env"""
    unseen_eval_frequency: int = 500_000
    """crossing only: evaluate on all 32 layouts outside training every this many steps (and at the end)"""
    unseen_eval_episodes: int = 10
    """crossing only: sampled-action episodes per unseen layout (one more takes the most likely action)"""
    diagnostics_frequency: int = 10
    """measure each loss term's gradient on the encoder every this many iterations"""

    # DBC (SPEC 8)
    bisim_coef: float = 0.5
    """weight of the bisimulation loss added to the PPO loss"""
    transition_coef: float = 1.0
    """weight of the forward-model loss"""
    reward_coef: float = 1.0
    """weight of the reward-decoder loss"""
    transition_hidden_dim: int = 512
    """hidden width of the forward model and reward decoder"""


def check_args(args: Args) -> list[str]:
    """Every invalid flag value, as messages that name the flag and its allowed values (each
    numeric flag has a rule); for another env than the crossing, whether it can run here."""
    rules = {
        "total_timesteps": POSITIVE,
        "learning_rate": POSITIVE,
        "num_envs": POSITIVE,
        "num_steps": POSITIVE,
        "gamma": UNIT_INTERVAL,
        "gae_lambda": UNIT_INTERVAL,
        "num_minibatches": POSITIVE,
        "update_epochs": POSITIVE,
        "clip_coef": NON_NEGATIVE,
        "ent_coef": NON_NEGATIVE,
        "vf_coef": NON_NEGATIVE,
        "max_grad_norm": POSITIVE,
        "feature_dim": POSITIVE,
        "train_return_window": POSITIVE,
        "eval_frequency": POSITIVE,
        "eval_episodes": POSITIVE,
        "unseen_eval_frequency": POSITIVE,
        "unseen_eval_episodes": POSITIVE,
        "diagnostics_frequency": POSITIVE,
        "bisim_coef": NON_NEGATIVE,
        "transition_coef": NON_NEGATIVE,
        "reward_coef": NON_NEGATIVE,
        "transition_hidden_dim": POSITIVE,
    }
    errors = invalid_flags(args, rules)
    if not errors and (args.num_envs * args.num_steps) % args.num_minibatches != 0:
        errors.append("--num-minibatches must divide --num-envs x --num-steps")
    if args.env_id == envs.CROSSING_ID:
        return errors
    crossing_only = {
        "unseen-eval-frequency": args.unseen_eval_frequency != Args.unseen_eval_frequency,
        "unseen-eval-episodes": args.unseen_eval_episodes != Args.unseen_eval_episodes,
    }
    errors += [
        f"--{f} applies to {envs.CROSSING_ID} only" for f, set_ in crossing_only.items() if set_
    ]
    try:
        env = envs.make_minigrid(args.env_id)
    except (gym.error.Error, ImportError) as error:
        return [*errors, f"--env-id {args.env_id}: {error}"]
    view, action_space = env.env.observation_space, env.action_space
    env.close()
    image = view.spaces.get("image") if isinstance(view, gym.spaces.Dict) else None
    if image is None or image.shape != (7, 7, 3):
        errors.append(f"--env-id {args.env_id}: needs MiniGrid's 7x7x3 image view, has {view}")
    if not isinstance(action_space, gym.spaces.Discrete):
        errors.append(f"--env-id {args.env_id}: needs a Discrete action space, has {action_space}")
    return errors


def make_env(
    args: Args, layouts: tuple[int, ...] = (), render_mode: Optional[str] = None
) -> gym.Env:
    """One env with episode statistics and the flat 147-value view: the crossing drawing one of
    `layouts` at each reset, or the other MiniGrid env --env-id (`layouts` unused)."""
    if args.env_id == envs.CROSSING_ID:
        env = envs.make_crossing(layouts, render_mode=render_mode)
    else:
        env = envs.make_minigrid(args.env_id, render_mode)
    return gym.wrappers.RecordEpisodeStatistics(env)


def make_vector_env(args: Args, layouts: list[tuple[int, ...]]) -> gym.vector.SyncVectorEnv:
    """One make_env env per entry of `layouts`.

    Same-step autoreset: the obs after a final step is the next episode's first, and the
    final obs is in info["final_obs"]; no phantom transition crosses the boundary.
    """
    return gym.vector.SyncVectorEnv(
        [lambda k=k: make_env(args, k) for k in layouts],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )


def layer_init(layer: nn.Linear, std: float = math.sqrt(2), bias_const: float = 0.0) -> nn.Linear:
    """Orthogonal weights with gain `std`, constant bias (CleanRL)."""
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    """Encoder phi: 147 -> 64 -> 64 tanh, shared by the policy head (7) and the value head (1)."""

    def __init__(self, obs_dim: int, num_actions: int, feature_dim: int = 64):
        super().__init__()
        self.encoder = nn.Sequential(
            layer_init(nn.Linear(obs_dim, feature_dim)),
            nn.Tanh(),
            layer_init(nn.Linear(feature_dim, feature_dim)),
            nn.Tanh(),
        )
        self.actor = layer_init(nn.Linear(feature_dim, num_actions), std=0.01)
        self.critic = layer_init(nn.Linear(feature_dim, 1), std=1.0)

    def get_action_and_value(self, x: torch.Tensor, action: Optional[torch.Tensor] = None):
        """(action, log pi(action), entropy, value, phi(x)); samples an action if none is given.

        The categorical distribution is written out (inverse-CDF sampling): constructing a
        torch.distributions.Categorical costs more than the network at batch size 1.
        """
        h = self.encoder(x)
        log_probs = self.actor(h).log_softmax(dim=-1)
        probs = log_probs.exp()
        if action is None:
            cdf = probs.cumsum(dim=-1)
            uniform = torch.rand(probs.shape[0], 1, device=probs.device) * cdf[:, -1:]
            action = (cdf < uniform).sum(dim=-1)
        log_prob = log_probs.gather(1, action[:, None]).squeeze(1)
        entropy = -(probs * log_probs).sum(dim=-1)
        return action, log_prob, entropy, self.critic(h), h


class RolloutPolicy:
    """The agent's sampling and value in numpy, for the rollout's batch-1 steps.

    At batch size 1 torch's per-op overhead makes its forward about 4x the same MLP in numpy.
    The weights are copied once per rollout (they do not change during it); the update's
    log pi_old and V_old are recomputed after the rollout in one batched torch forward.
    """

    def __init__(self, agent: Agent):
        linears = (agent.encoder[0], agent.encoder[2], agent.actor, agent.critic)
        self.layers = [  # copies of (W.T, b): x @ W.T + b is nn.Linear's x -> y
            (lin.weight.detach().cpu().numpy().T.copy(), lin.bias.detach().cpu().numpy().copy())
            for lin in linears
        ]

    def encode(self, x: np.ndarray) -> np.ndarray:
        (w1, b1), (w2, b2) = self.layers[:2]
        return np.tanh(np.tanh(x @ w1 + b1) @ w2 + b2)

    def sample(self, x: np.ndarray, uniform: np.ndarray) -> np.ndarray:
        """Actions by Agent.get_action_and_value's inverse-CDF rule, given its (N, 1) uniforms."""
        w, b = self.layers[2]
        logits = self.encode(x) @ w + b
        probs = np.exp(logits - logits.max(axis=-1, keepdims=True))
        cdf = (probs / probs.sum(axis=-1, keepdims=True)).cumsum(axis=-1)
        return (cdf < uniform * cdf[:, -1:]).sum(axis=-1)

    def value(self, x: np.ndarray) -> np.ndarray:
        w, b = self.layers[3]
        return (self.encode(x) @ w + b)[:, 0]


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    episode_ends: np.ndarray,
    next_value: np.ndarray,
    gamma: float,
    gae_lambda: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalized advantage estimation (Schulman et al. 2016) over a (T, N) rollout.

    episode_ends[t] is 1 where step t ended an episode (terminated or truncated): nothing is
    bootstrapped across it. A truncated step's reward already holds gamma * V(final obs).
    next_value is V of the observation after the last step. Returns (advantages, returns).
    In numpy: the loop's ops on (N,) rows cost a fraction of torch's.
    """
    advantages = np.zeros_like(rewards)
    last_gae = np.zeros_like(next_value)
    for t in reversed(range(rewards.shape[0])):
        next_values = next_value if t == rewards.shape[0] - 1 else values[t + 1]
        nonterminal = 1.0 - episode_ends[t]
        delta = rewards[t] + gamma * next_values * nonterminal - values[t]
        last_gae = delta + gamma * gae_lambda * nonterminal * last_gae
        advantages[t] = last_gae
    return advantages, advantages + values


def ppo_loss(
    agent: Agent,
    obs: torch.Tensor,
    actions: torch.Tensor,
    logprobs: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    values: torch.Tensor,
    args: Args,
) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]:
    """PPO's loss on one minibatch (SPEC 6, CleanRL), r = pi(a|s) / pi_old(a|s):
        policy: mean max(-A r, -A clip(r, 1 - eps, 1 + eps)), A normalized in the minibatch;
        value: 0.5 mean max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2);
        loss = policy - ent_coef * mean entropy + vf_coef * value.
    Returns the loss, its terms with the KL estimates and the clipped fraction (no gradient
    in those two), and phi(obs).
    """
    _, newlogprob, entropy, newvalue, h = agent.get_action_and_value(obs, actions)
    logratio = newlogprob - logprobs
    ratio = logratio.exp()
    with torch.no_grad():
        old_approx_kl = (-logratio).mean()
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1.0).abs() > args.clip_coef).float().mean()
    if args.norm_adv:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    pg_loss1 = -advantages * ratio
    pg_loss2 = -advantages * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
    pg_loss = torch.max(pg_loss1, pg_loss2).mean()
    newvalue = newvalue.view(-1)
    if args.clip_vloss:
        v_loss_unclipped = (newvalue - returns) ** 2
        v_clipped = values + torch.clamp(newvalue - values, -args.clip_coef, args.clip_coef)
        v_loss_clipped = (v_clipped - returns) ** 2
        v_loss = 0.5 * torch.max(v_loss_unclipped, v_loss_clipped).mean()
    else:
        v_loss = 0.5 * ((newvalue - returns) ** 2).mean()
    entropy_loss = entropy.mean()
    loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef
    stats = {
        "value_loss": v_loss,
        "policy_loss": pg_loss,
        "entropy": entropy_loss,
        "old_approx_kl": old_approx_kl,
        "approx_kl": approx_kl,
        "clipfrac": clipfrac,
    }
    return loss, stats, h


@torch.no_grad()
def evaluate(
    agent: Agent, eval_envs: gym.vector.VectorEnv, seed: int, device, greedy: bool = False
) -> np.ndarray:
    """Return of the first episode of each eval env, actions sampled from the policy (or, if
    greedy, its most likely action).

    Sampling uses its own generator, so evaluating leaves the training run's RNG untouched.
    """
    obs, _ = eval_envs.reset(seed=seed)
    rng = np.random.default_rng(seed)
    returns = np.zeros(eval_envs.num_envs)
    running = np.ones(eval_envs.num_envs, dtype=bool)
    while running.any():
        logits = agent.actor(agent.encoder(torch.as_tensor(obs, device=device)))
        if greedy:
            action = logits.argmax(dim=-1).cpu().numpy()
        else:
            cdf = logits.softmax(dim=-1).cumsum(dim=-1).cpu().numpy()
            action = (cdf < rng.random((len(cdf), 1)) * cdf[:, -1:]).sum(axis=1)
        obs, rewards, terminations, truncations, _ = eval_envs.step(action)
        returns += rewards * running
        running &= ~(terminations | truncations)
    return returns


class TransitionModel(nn.Module):
    """Deterministic forward model T(h, onehot a) -> h': Linear -> LayerNorm -> ReLU -> Linear."""

    def __init__(self, feature_dim: int, num_actions: int, hidden_dim: int = 512):
        super().__init__()
        self.num_actions = num_actions
        self.net = nn.Sequential(
            nn.Linear(feature_dim + num_actions, hidden_dim),
            nn.LayerNorm(hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, feature_dim),
        )

    def forward(self, h: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        onehot = F.one_hot(actions, self.num_actions).to(h.dtype)
        return self.net(torch.cat([h, onehot], dim=1))


class RewardDecoder(nn.Module):
    """R(h') -> r: Linear -> LayerNorm -> ReLU -> Linear (DBC)."""

    def __init__(self, feature_dim: int, hidden_dim: int = 512):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(feature_dim, hidden_dim),
            nn.LayerNorm(hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, 1),
        )

    def forward(self, next_h: torch.Tensor) -> torch.Tensor:
        return self.net(next_h)


def bisimulation_target(
    rewards: torch.Tensor, pred_next_h: torch.Tensor, gamma: float, perm: torch.Tensor
) -> torch.Tensor:
    """DBC's target (Zhang et al. 2021, eq. 4) in the elementwise Huber form of the reference code.

    Pairs (i, j = perm(i)), per latent dimension k, with H the Huber (smooth L1) penalty:
        target_ik = H(r_i - r_j) + gamma * H(T(h_i, a_i)_k - T(h_j, a_j)_k).
    """
    reward_dist = F.smooth_l1_loss(rewards, rewards[perm], reduction="none")
    transition_dist = F.smooth_l1_loss(pred_next_h, pred_next_h[perm], reduction="none")
    return reward_dist + gamma * transition_dist


def bisimulation_loss(h: torch.Tensor, target: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """DBC's loss: mean_ik (H(h_ik - h_jk) - target_ik)^2; the target is fixed, and the gradient
    reaches both members of each pair of h."""
    z_dist = F.smooth_l1_loss(h, h[perm], reduction="none")
    return (z_dist - target.detach()).pow(2).mean()


def representation_losses(
    batch: dict[str, torch.Tensor],
    agent: Agent,
    transition_model: TransitionModel,
    reward_decoder: RewardDecoder,
    gamma: float,
    perm: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """DBC's bisimulation, forward-model and reward losses on a minibatch, unweighted; batch["h"]
    is phi(obs) from the PPO loss, so that both losses share one graph."""
    h = batch["h"]
    with torch.no_grad():
        next_h = agent.encoder(batch["next_obs"])
    pred_next_h = transition_model(h, batch["actions"])
    with torch.no_grad():
        target = bisimulation_target(batch["rewards"], pred_next_h, gamma, perm)
    return {
        "bisim_loss": bisimulation_loss(h, target, perm),
        "transition_loss": 0.5 * (pred_next_h - next_h).pow(2).mean(),
        "reward_loss": F.mse_loss(reward_decoder(pred_next_h), batch["rewards"]),
    }


@torch.no_grad()
def metric_diagnostics(
    batch: dict[str, torch.Tensor],
    agent: Agent,
    transition_model: TransitionModel,
    reward_decoder: RewardDecoder,
    gamma: float,
    perm: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """The metric's batch means on the pairs of representation_losses (same arguments): learned
    distance, target, reward distance and the embedding's spread (diagnostics)."""
    h, rewards = batch["h"], batch["rewards"]
    target = bisimulation_target(rewards, transition_model(h, batch["actions"]), gamma, perm)
    return {
        "learned_distance": F.smooth_l1_loss(h, h[perm]),
        "target": target.mean(),
        "reward_distance": (rewards - rewards[perm]).abs().mean(),
        "embedding_std": h.std(dim=0).mean(),
    }


def encoder_grad_norms(
    terms: dict[str, torch.Tensor], encoder: nn.Module
) -> dict[str, torch.Tensor]:
    """L2 norm of each weighted loss term's gradient on the encoder's parameters (diagnostics)."""
    params = list(encoder.parameters())
    norms = {}
    for name, term in terms.items():
        grads = torch.autograd.grad(term, params, retain_graph=True, allow_unused=True)
        norms[name] = torch.linalg.vector_norm(
            torch.cat([g.flatten() for g in grads if g is not None] or [term.new_zeros(1)])
        )
    return norms


def second_half_medians(history: dict[str, list[tuple[int, float]]], total_steps: int) -> dict:
    """Median of each logged diagnostic over the points logged after step total_steps / 2.

    The scripts keep these in summary.json, so a run's late-training gradient norms and metric
    distances can be read without its event file. A diagnostic never logged there is left out.
    """
    medians = {}
    for name, points in history.items():
        late = [value for step, value in points if step > total_steps / 2]
        if late:
            medians[name] = float(np.median(late))
    return medians


def clip_grad_norm(params: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """nn.utils.clip_grad_norm_'s rule: scale all gradients by min(1, max_norm / (norm + 1e-6)),
    norm the L2 norm of all of them (the norm of the per-tensor norms, as torch computes it);
    without the library's grouping and checks it costs half as much per step."""
    grads = [p.grad for p in params if p.grad is not None]
    norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    torch._foreach_mul_(grads, torch.clamp(max_norm / (norm + 1e-6), max=1.0))
    return norm


# ---------------------------------------------------------------------------------------------
# Run plumbing, the same in every script (tests/test_script_blocks.py checks it): flag rules,
# which code ran, NaN checks, summary.json, and Ctrl-C / SIGTERM.
# ---------------------------------------------------------------------------------------------

Rule = tuple[Callable[[Any], bool], str]  # (is_valid, what a valid value must do)
POSITIVE: Rule = (lambda v: v > 0, "be > 0")
NON_NEGATIVE: Rule = (lambda v: v >= 0, "be >= 0")
UNIT_INTERVAL: Rule = (lambda v: 0.0 <= v <= 1.0, "lie in [0, 1]")
# The run flags (Args' first block): --eval-model keeps these of the command line, and takes
# every other flag from the saved run.
RUN_FLAGS = (
    *("exp_name", "seed", "torch_deterministic", "cuda", "track", "wandb_project_name"),
    *("wandb_entity", "capture_video", "save_model", "eval_model", "run_dir", "run_name"),
    *("progress_bar", "torch_threads", "eval_episodes"),
)
# envs.eval_seed keeps every evaluation's seeds apart from the training seeds 0 .. 999.
RUN_RULES: dict[str, Rule] = {
    "seed": (lambda v: 0 <= v < 1000, "lie in 0 .. 999"),
    "torch_threads": NON_NEGATIVE,
}


def invalid_flags(args, rules: dict[str, Rule]) -> list[str]:
    """A message naming the flag and its allowed values for each flag that breaks its rule."""
    return [
        f"--{name.replace('_', '-')} must {allowed}, got {getattr(args, name)}"
        for name, (is_valid, allowed) in {**RUN_RULES, **rules}.items()
        if not is_valid(getattr(args, name))
    ]


def code_version() -> str:
    """The code that runs, kept in summary.json: the git commit (12 hex digits) when this
    script and envs.py are both tracked and unmodified in it, else "sha256:" and the first 12
    hex digits of the two files' hash (a copied or edited script is never a clean commit)."""
    paths = [os.path.abspath(__file__), os.path.abspath(envs.__file__)]
    folder = os.path.dirname(paths[0])
    try:
        git = ["git", "-C", folder]
        commit = subprocess.run(
            [*git, "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        subprocess.run(
            [*git, "ls-files", "--error-unmatch", *paths], capture_output=True, check=True
        )
        subprocess.run([*git, "diff", "--quiet", "HEAD", "--", *paths], check=True)
        return commit
    except (OSError, subprocess.CalledProcessError):
        digest = hashlib.sha256()
        for path in paths:
            with open(path, "rb") as f:
                digest.update(f.read())
        return "sha256:" + digest.hexdigest()[:12]


def divergence(losses: dict[str, torch.Tensor], global_step: int) -> Optional[str]:
    """Names the first loss that is NaN or infinite and the step (a diverged run), or None."""
    for name, value in losses.items():
        value = float(value.detach())
        if not math.isfinite(value):
            return f"loss '{name}' became {value} at step {global_step}"
    return None


def check_finite(losses: dict[str, torch.Tensor], global_step: int) -> dict[str, float]:
    """The losses as floats; stops the run with the loss's name if one is NaN or infinite."""
    reason = divergence(losses, global_step)
    if reason:
        raise FloatingPointError(f"{reason}; stopping the run")
    return {name: float(value.detach()) for name, value in losses.items()}


def write_summary(run_path: str, summary: dict) -> None:
    """summary.json, written whole and then renamed: a run killed here leaves no partial file."""
    path = os.path.join(run_path, "summary.json")
    with open(path + ".tmp", "w") as f:
        json.dump(summary, f, indent=2)
    os.replace(path + ".tmp", path)


class StopRequest:
    """Ctrl-C or SIGTERM asks the run to stop after the current step: it then writes its
    summary.json marked interrupted, scored at its last evaluation. A second Ctrl-C stops at once."""

    def __init__(self):
        self.signal: Optional[str] = None
        signal.signal(signal.SIGINT, self._handle)
        signal.signal(signal.SIGTERM, self._handle)

    def _handle(self, signum, frame) -> None:
        if self.signal is not None:
            raise KeyboardInterrupt
        self.signal = signal.Signals(signum).name


if __name__ == "__main__":
    args = tyro.cli(Args, description=__doc__.splitlines()[0])
    if args.eval_model:  # the saved run's env and network flags, this command's run flags
        try:
            saved = torch.load(args.eval_model, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, pickle.UnpicklingError) as error:
            sys.exit(f"error: cannot read --eval-model {args.eval_model}: {error}")
        args = replace(args, **{k: v for k, v in saved["args"].items() if k not in RUN_FLAGS})
    if errors := check_args(args):
        sys.exit("error: " + "; ".join(errors))
    env_name = args.env_id.replace("/", "-")
    run_name = args.run_name or f"{env_name}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_path = os.path.join(args.run_dir, run_name)
    try:
        os.makedirs(run_path, exist_ok=True)
    except OSError as error:
        sys.exit(f"error: cannot create the run folder {run_path}: {error.strerror}")
    if args.track:
        import wandb

        wandb.init(
            project=args.wandb_project_name,
            entity=args.wandb_entity,
            sync_tensorboard=True,
            config=vars(args),
            name=run_name,
            dir=run_path,
            save_code=True,
        )
    writer = SummaryWriter(run_path)
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()),
    )

    # TRY NOT TO MODIFY: seeding (SPEC 1), threads, device
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.use_deterministic_algorithms(args.torch_deterministic, warn_only=True)
    torch.set_num_threads(args.torch_threads or int(os.environ.get("OMP_NUM_THREADS", "1")))
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    version = code_version()
    stop = StopRequest()

    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = math.ceil(args.total_timesteps / batch_size)

    if args.env_id == envs.CROSSING_ID:  # train on 10 layouts; test on 3 others, one env each
        train_layouts = [envs.TRAIN_LAYOUTS] * args.num_envs
        test_layouts = [(k,) for k in envs.TEST_LAYOUTS for _ in range(args.eval_episodes)]
        # Generalization beyond the paper's 3 test layouts: all 32 layouts outside training.
        unseen = envs.ALL_UNSEEN_LAYOUTS
    else:  # another MiniGrid env: its own episodes, tested on the eval seeds; no layouts
        train_layouts, test_layouts, unseen = [()] * args.num_envs, [()] * args.eval_episodes, ()
    train_envs = make_vector_env(args, train_layouts)
    eval_envs = make_vector_env(args, test_layouts)
    if unseen:
        unseen_layouts = [(k,) for k in unseen for _ in range(args.unseen_eval_episodes)]
        unseen_envs = make_vector_env(args, unseen_layouts)
        greedy_envs = make_vector_env(args, [(k,) for k in unseen])
    if args.capture_video:  # one more test episode per test evaluation, recorded
        video_folder = os.path.join(run_path, "videos")
        video_envs = gym.vector.SyncVectorEnv(
            [
                lambda: gym.wrappers.RecordVideo(
                    make_env(args, envs.TEST_LAYOUTS, "rgb_array"),
                    video_folder,
                    lambda _: True,
                    name_prefix="eval",
                )
            ]
        )
    train_envs.action_space.seed(args.seed)
    obs_dim = train_envs.single_observation_space.shape[0]
    num_actions = train_envs.single_action_space.n

    agent = Agent(obs_dim, num_actions, args.feature_dim).to(device)
    # DBC: forward model and reward decoder, trained with the agent by one optimizer.
    transition_model = TransitionModel(args.feature_dim, num_actions, args.transition_hidden_dim)
    reward_decoder = RewardDecoder(args.feature_dim, args.transition_hidden_dim)
    transition_model, reward_decoder = transition_model.to(device), reward_decoder.to(device)
    params = [*agent.parameters(), *transition_model.parameters(), *reward_decoder.parameters()]
    # fused: one kernel per step instead of a dozen small ops per tensor (1.6x on this update)
    optimizer = optim.Adam(params, lr=args.learning_rate, eps=1e-5, fused=True)

    if args.eval_model:  # evaluate the saved networks (and record them), no training
        agent.load_state_dict(saved["agent"])
        test_seed = envs.eval_seed(args.seed, 0, eval_envs.num_envs)
        test_returns = evaluate(agent, eval_envs, test_seed, device)
        if args.capture_video:
            evaluate(agent, video_envs, test_seed, device)
            video_envs.close()
        writer.add_scalar("eval/test_return", test_returns.mean(), 0)
        writer.close()
        print(
            f"{args.eval_model}: test return {test_returns.mean():.3f} ({test_returns.std():.3f}) "
            f"over {len(test_returns)} episodes; {run_path}"
        )
        sys.exit(0)

    # Rollout storage in numpy (the steps run no torch op), converted once per rollout.
    obs = np.zeros((args.num_steps, args.num_envs, obs_dim), dtype=np.float32)
    actions = np.zeros((args.num_steps, args.num_envs), dtype=np.int64)
    rewards = np.zeros((args.num_steps, args.num_envs), dtype=np.float32)
    episode_ends = np.zeros((args.num_steps, args.num_envs), dtype=np.float32)
    # The representation losses need each step's real next observation (the final one at ends).
    next_obs_buf = np.zeros((args.num_steps, args.num_envs, obs_dim), dtype=np.float32)
    env_rewards = np.zeros((args.num_steps, args.num_envs), dtype=np.float32)

    global_step, num_episodes, next_eval, last_test = 0, 0, args.eval_frequency, float("nan")
    next_unseen_eval, unseen_history, unseen_time = args.unseen_eval_frequency, [], 0.0
    train_returns: deque[float] = deque(maxlen=args.train_return_window)
    eval_history, train_history, logged = [], [], {}
    diagnostics: dict[str, list[tuple[int, float]]] = defaultdict(list)  # summary.json medians
    start_time, eval_time = time.time(), 0.0
    test_returns = np.full(eval_envs.num_envs, np.nan)  # until the first evaluation
    last_unseen, last_greedy, unseen_success, unseen_success_greedy = math.nan, math.nan, {}, {}
    progress = tqdm(
        total=num_iterations * batch_size,
        disable=None if args.progress_bar else True,  # None: shown when stderr is a terminal
        dynamic_ncols=True,
        desc=run_name[:40],
    )
    next_obs, _ = train_envs.reset(seed=args.seed)

    for iteration in range(1, num_iterations + 1):
        # ALGO LOGIC: rollout (num_steps steps of each env)
        # The rollout's policy in numpy, sampling from torch's generator one uniform per env and
        # step, in the order Agent.get_action_and_value draws them.
        policy = RolloutPolicy(agent)
        uniforms = torch.rand(args.num_steps, args.num_envs, 1).numpy()
        for step in range(args.num_steps):
            global_step += args.num_envs
            obs[step] = next_obs
            action = policy.sample(next_obs, uniforms[step])
            actions[step] = action
            next_obs, reward, terminations, truncations, infos = train_envs.step(action)
            ended = terminations | truncations
            reward = reward.astype(np.float32)
            env_rewards[step] = reward  # DBC's reward term uses the env's reward, unbootstrapped
            real_next_obs = next_obs.copy()
            if ended.any():
                real_next_obs[ended] = np.stack(infos["final_obs"][ended])
            next_obs_buf[step] = real_next_obs
            # MiniGrid also flags truncation when the goal is reached on the last step: terminal.
            bootstrap = truncations & ~terminations
            if bootstrap.any():
                # Truncation is not terminal: bootstrap from the value of the final observation.
                final_values = policy.value(np.stack(infos["final_obs"][bootstrap]))
                reward[bootstrap] += args.gamma * final_values
            rewards[step] = reward
            episode_ends[step] = ended
            for i in np.flatnonzero(ended):
                episode = infos["final_info"]["episode"]
                num_episodes += 1
                train_returns.append(float(episode["r"][i]))
                writer.add_scalar("charts/episodic_return", float(episode["r"][i]), global_step)
                writer.add_scalar("charts/episodic_length", int(episode["l"][i]), global_step)
            if stop.signal:
                break
        if stop.signal:  # a rollout cut short is not learned from
            break

        # log pi_old(a|s) and V_old(s) of the whole rollout in one batched forward.
        b_obs = torch.as_tensor(obs.reshape((-1, obs_dim)), device=device)
        b_actions = torch.as_tensor(actions.reshape(-1), device=device)
        b_next_obs = torch.as_tensor(next_obs_buf.reshape((-1, obs_dim)), device=device)
        b_env_rewards = torch.as_tensor(env_rewards.reshape((-1, 1)), device=device)
        with torch.no_grad():
            _, b_logprobs, _, b_values, _ = agent.get_action_and_value(b_obs, b_actions)
        b_values = b_values.flatten()
        values = b_values.cpu().numpy().reshape((args.num_steps, args.num_envs))

        # ALGO LOGIC: advantages (GAE); no bootstrap across episode ends.
        next_value = policy.value(next_obs)
        advantages, returns = compute_gae(
            rewards, values, episode_ends, next_value, args.gamma, args.gae_lambda
        )
        b_advantages = torch.as_tensor(advantages.reshape(-1), device=device)
        b_returns = torch.as_tensor(returns.reshape(-1), device=device)

        # ALGO LOGIC: PPO update, clipped surrogate and clipped value loss (CleanRL).
        b_inds = np.arange(batch_size)
        clipfracs = []
        measure, grad_norms = iteration % args.diagnostics_frequency == 0, {}
        for _epoch in range(args.update_epochs):
            np.random.shuffle(b_inds)
            for start in range(0, batch_size, minibatch_size):
                mb_inds = torch.as_tensor(b_inds[start : start + minibatch_size], device=device)
                loss, ppo_stats, h = ppo_loss(
                    agent,
                    b_obs[mb_inds],
                    b_actions[mb_inds],
                    b_logprobs[mb_inds],
                    b_advantages[mb_inds],
                    b_returns[mb_inds],
                    b_values[mb_inds],
                    args,
                )
                clipfracs.append(ppo_stats.pop("clipfrac"))
                # DBC: bisimulation + forward model + reward decoder on the same minibatch.
                batch = {
                    "h": h,
                    "actions": b_actions[mb_inds],
                    "next_obs": b_next_obs[mb_inds],
                    "rewards": b_env_rewards[mb_inds],
                }
                perm = torch.randperm(len(mb_inds), device=device)
                repr_losses = representation_losses(
                    batch, agent, transition_model, reward_decoder, args.gamma, perm
                )
                terms = {
                    "rl_loss": loss,
                    "bisim_loss": args.bisim_coef * repr_losses["bisim_loss"],
                    "transition_loss": args.transition_coef * repr_losses["transition_loss"],
                    "reward_loss": args.reward_coef * repr_losses["reward_loss"],
                }
                # Diagnostics: what each term pulls on phi, on one minibatch per measured iteration;
                # the metric's means on the iteration's last minibatch (logged once per iteration).
                if measure and _epoch == 0 and start == 0:
                    grad_norms = encoder_grad_norms(terms, agent.encoder)
                if _epoch == args.update_epochs - 1 and start + minibatch_size == batch_size:
                    metric = metric_diagnostics(
                        batch, agent, transition_model, reward_decoder, args.gamma, perm
                    )
                loss = sum(terms.values())
                optimizer.zero_grad()
                loss.backward()
                clip_grad_norm(params, args.max_grad_norm)
                optimizer.step()

        y_pred, y_true = values.reshape(-1), returns.reshape(-1)
        var_y = np.var(y_true)
        explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
        losses = {**ppo_stats, **repr_losses}
        logged = check_finite(losses, global_step)
        for name, value in logged.items():
            writer.add_scalar(f"losses/{name}", value, global_step)
        writer.add_scalar("losses/clipfrac", torch.stack(clipfracs).mean().item(), global_step)
        writer.add_scalar("losses/explained_variance", explained_var, global_step)
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("charts/SPS", global_step / (time.time() - start_time), global_step)
        if train_returns:
            writer.add_scalar("charts/train_return", np.mean(train_returns), global_step)
        for prefix, group in (("grad_norms", grad_norms), ("metric", metric)):
            for name, value in group.items():
                diagnostics[f"{prefix}/{name}"].append((global_step, value.item()))
                writer.add_scalar(f"{prefix}/{name}", value.item(), global_step)

        if global_step >= next_eval or iteration == num_iterations:
            eval_start = time.time()
            test_seed = envs.eval_seed(args.seed, len(eval_history), eval_envs.num_envs)
            test_returns = evaluate(agent, eval_envs, test_seed, device)
            if args.capture_video:
                evaluate(agent, video_envs, test_seed, device)
            eval_time += time.time() - eval_start
            while next_eval <= global_step:
                next_eval += args.eval_frequency
            last_test = float(test_returns.mean())
            train_return = float(np.mean(train_returns)) if train_returns else float("nan")
            eval_history.append([global_step, last_test])
            train_history.append([global_step, train_return])
            writer.add_scalar("eval/test_return", last_test, global_step)
            writer.add_scalar("eval/test_return_std", float(test_returns.std()), global_step)
            progress.write(f"step {global_step}: train {train_return:.3f}, test {last_test:.3f}")
        if unseen and (global_step >= next_unseen_eval or iteration == num_iterations):
            eval_start = time.time()
            unseen_seed = envs.eval_seed(args.seed, len(unseen_history), unseen_envs.num_envs, 1)
            unseen_returns = evaluate(agent, unseen_envs, unseen_seed, device)
            greedy_returns = evaluate(agent, greedy_envs, unseen_seed, device, greedy=True)
            unseen_time += time.time() - eval_start
            while next_unseen_eval <= global_step:
                next_unseen_eval += args.unseen_eval_frequency
            last_unseen, last_greedy = float(unseen_returns.mean()), float(greedy_returns.mean())
            unseen_history.append([global_step, last_unseen, last_greedy])
            writer.add_scalar("eval/unseen_return", last_unseen, global_step)
            writer.add_scalar("eval/unseen_return_greedy", last_greedy, global_step)
            # Success (return > 0) per unseen layout: sampled-action rate, greedy 0 or 1.
            successes = (unseen_returns > 0).reshape(len(unseen), -1)
            unseen_success = {str(k): float(r.mean()) for k, r in zip(unseen, successes)}
            unseen_success_greedy = {str(k): float(r > 0) for k, r in zip(unseen, greedy_returns)}
        progress.update(batch_size)
        progress.set_postfix(
            SPS=int(global_step / (time.time() - start_time)),
            train=f"{np.mean(train_returns) if train_returns else float('nan'):.3f}",
            test=f"{last_test:.3f}",
        )
        if stop.signal:
            break

    progress.close()
    wall_time = time.time() - start_time
    if args.save_model:
        nets = {
            "agent": agent,
            "transition_model": transition_model,
            "reward_decoder": reward_decoder,
        }
        checkpoint = {"args": asdict(args), **{k: m.state_dict() for k, m in nets.items()}}
        torch.save(checkpoint, os.path.join(run_path, "model.pt"))
    summary = {
        "args": asdict(args),
        "code_version": version,
        "interrupted": stop.signal is not None,  # Ctrl-C or SIGTERM: scored at its last evaluation
        "metrics": {
            "final_train_return": float(np.mean(train_returns)) if train_returns else float("nan"),
            "final_test_return": last_test,
            "final_test_return_std": float(test_returns.std()),
            "final_unseen_return": last_unseen,
            "final_unseen_return_greedy": last_greedy,
            "num_episodes": num_episodes,
            **{f"final_{k}": v for k, v in logged.items()},
        },
        "eval_curve": eval_history,
        "unseen_curve": unseen_history,
        "unseen_layout_success": unseen_success,  # at the last unseen evaluation
        "unseen_layout_success_greedy": unseen_success_greedy,
        "train_curve": train_history,
        "diagnostics": second_half_medians(diagnostics, global_step),
        "wall_time": wall_time,
        "sps": global_step / wall_time,
        "eval_time": eval_time,
        "unseen_eval_time": unseen_time,
        "train_sps": global_step / (wall_time - eval_time - unseen_time),
    }
    write_summary(run_path, summary)
    train_envs.close()
    eval_envs.close()
    if unseen:
        unseen_envs.close()
        greedy_envs.close()
    if args.capture_video:
        video_envs.close()
    writer.close()
    if stop.signal:
        print(
            f"{stop.signal}: stopped at step {global_step}, last test {last_test:.3f}; {run_path}"
        )
        sys.exit(128 + signal.Signals[stop.signal].value)
    print(
        f"final train {summary['metrics']['final_train_return']:.3f}, test {last_test:.3f}; "
        f"{summary['sps']:.0f} steps/s; {run_path}"
    )
