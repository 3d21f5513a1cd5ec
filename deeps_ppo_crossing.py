"""PPO + RAPID, then DeePS state aggregation, on MiniGrid simple crossing or any MiniGrid env: the paper's method.

Paper: "Deep Policy Similarities" (DeePS), section "Crossing environment" (Table 5, DeePS row):
"we first train the DeePS model with an additional RAPID loss for 1,000,000 timesteps to
establish a strong baseline policy ... before applying state aggregation for the remaining
500,000 timesteps". This script adds to `rapid_ppo.py` a forward model T(h, onehot a) trained
from the start, a tanh projection psi, and from `--aggregation-start` on the DeePS loss (the
policy similarity metric, Agarwal et al. 2021, with a total-variation policy distance) in place
of RAPID's imitation. Spec: SPEC.md sections 1, 2.2, 6, 7 and 9.

Run:
    python deeps_ppo_crossing.py --seed 1
    python deeps_ppo_crossing.py --total-timesteps 200000 --aggregation-start 150000 --num-envs 4
    python deeps_ppo_crossing.py --env-id MiniGrid-Empty-5x5-v0 --total-timesteps 20000
    python deeps_ppo_crossing.py --eval-model runs/RUN/model.pt --capture-video
    tensorboard --logdir runs
"""

from __future__ import annotations

import copy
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
from typing import Any, Literal, Optional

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

    # RAPID (SPEC 7)
    ranking_buffer_size: int = 10_000
    """capacity of the ranking buffer, in (observation, action) rows"""
    return_score_coef: float = 1.0
    """weight of the episode return in the episode score"""
    local_score_coef: float = 0.1
    """weight of the local score (distinct observations / length)"""
    global_score_coef: float = 0.001
    """weight of the global score (mean of 1 / sqrt(count) of the episode's observations)"""
    imitation_steps: int = 5
    """cross-entropy steps per finished episode (run after each PPO update)"""
    imitation_batch_size: int = 256
    """rows drawn uniformly with replacement from the ranking buffer per imitation step"""

    # DeePS (SPEC 9)
    aggregation_start: int = 1_000_000
    """step at which RAPID's imitation stops and the DeePS loss starts"""
    deeps_coef: float = 0.5
    """weight of the DeePS loss added to the PPO loss"""
    transition_coef: float = 1.0
    """weight of the forward-model loss (trained from the start)"""
    transition_hidden_dim: int = 512
    """hidden width of the forward model"""
    projection_dim: int = 32
    """output width of the projection psi (the metric space is [-1, 1]^projection_dim)"""
    deeps_target_tau: float = 1.0
    """W reads Polyak copies of T and psi, moved this far towards them after every step; 1: the online T and psi"""
    deeps_next_states: Literal["model", "observed"] = "model"
    """model: W from T's next state for every action; observed: one sample of W, the observed next states (on-policy actions)"""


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
        "ranking_buffer_size": POSITIVE,
        "return_score_coef": NON_NEGATIVE,
        "local_score_coef": NON_NEGATIVE,
        "global_score_coef": NON_NEGATIVE,
        "imitation_steps": NON_NEGATIVE,
        "imitation_batch_size": POSITIVE,
        "aggregation_start": NON_NEGATIVE,
        "deeps_coef": NON_NEGATIVE,
        "transition_coef": NON_NEGATIVE,
        "transition_hidden_dim": POSITIVE,
        "projection_dim": POSITIVE,
        "deeps_target_tau": (lambda v: 0.0 < v <= 1.0, "lie in (0, 1]"),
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


class RankingBuffer:
    """RAPID's ranking buffer (Zha et al. 2021): the best-scored (observation, action) rows.

    An inserted episode scores S = w_R * R + w_local * local + w_global * global, with R its
    return, local = distinct observations / length, and global = mean over its rows of
    1 / sqrt(N(o)), N(o) counting o over every episode ever inserted (dropped ones included).
    Rows of an episode share its score. At each insert all retained scores are recomputed (N
    changed) and only the best `capacity` rows are kept (ties keep the older rows), so at most
    the lowest-ranked retained episode is cut; its global score is then over its retained rows.
    Each distinct observation gets an id (a dict keyed by its bytes) and is stored once; a row
    holds its observation's id.
    """

    def __init__(self, capacity: int, obs_dim: int, coefs=(1.0, 0.1, 0.001), seed: int = 0):
        self.capacity, self.coefs = capacity, coefs
        self.rng = np.random.default_rng(seed)
        self.ids: dict[bytes, int] = {}  # observation -> id
        self.counts = np.zeros(0, dtype=np.int64)  # N(o) by id
        self.id_obs = np.zeros((1, obs_dim), dtype=np.float32)  # observation by id (grows x2)
        # One entry per retained row, in insertion order.
        self.obs_ids = np.zeros(0, dtype=np.int64)
        self.actions = np.zeros(0, dtype=np.int64)
        self.episode = np.zeros(0, dtype=np.int64)
        self.returns = np.zeros(0)
        self.local = np.zeros(0)
        self.scores = np.zeros(0)
        self.num_episodes = 0

    def __len__(self) -> int:
        return len(self.obs_ids)

    @property
    def obs(self) -> np.ndarray:
        return self.id_obs[self.obs_ids]

    def observation_ids(self, obs: np.ndarray) -> np.ndarray:
        """Stable integer id of each observation row; unseen observations get new ids."""
        obs = np.asarray(obs, dtype=np.float32)
        ids = np.array([self.ids.setdefault(o.tobytes(), len(self.ids)) for o in obs], np.int64)
        if len(self.ids) > len(self.id_obs):
            self.id_obs = np.resize(self.id_obs, (2 * len(self.ids), obs.shape[1]))
        self.id_obs[ids] = obs
        self.counts = np.pad(self.counts, (0, len(self.ids) - len(self.counts)))
        return ids

    def insert(self, obs: np.ndarray, actions: np.ndarray, episode_return: float) -> None:
        """Adds one finished episode, recomputes every score and keeps the best rows."""
        ids = self.observation_ids(obs)
        np.add.at(self.counts, ids, 1)
        n = len(ids)
        self.obs_ids = np.concatenate([self.obs_ids, ids])
        self.actions = np.concatenate([self.actions, actions])
        self.episode = np.concatenate([self.episode, np.full(n, self.num_episodes)])
        self.returns = np.concatenate([self.returns, np.full(n, float(episode_return))])
        self.local = np.concatenate([self.local, np.full(n, len(np.unique(ids)) / n)])
        self.num_episodes += 1
        # Global score per retained episode (its rows are contiguous, in insertion order).
        _, starts, lengths = np.unique(self.episode, return_index=True, return_counts=True)
        novelty = np.add.reduceat(1.0 / np.sqrt(self.counts[self.obs_ids]), starts) / lengths
        w_return, w_local, w_global = self.coefs
        self.scores = (
            w_return * self.returns + w_local * self.local + w_global * np.repeat(novelty, lengths)
        )
        if len(self.scores) > self.capacity:  # the best rows, in insertion order
            keep = np.sort(np.argsort(-self.scores, kind="stable")[: self.capacity])
            for name in ("obs_ids", "actions", "episode", "returns", "local", "scores"):
                setattr(self, name, getattr(self, name)[keep])

    def sample(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """`batch_size` rows drawn uniformly with replacement: (observations, actions)."""
        rows = self.rng.integers(0, len(self), size=batch_size)
        return self.id_obs[self.obs_ids[rows]], self.actions[rows]


def imitation_loss(agent: Agent, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """RAPID's behaviour cloning: cross-entropy -mean log pi(a|o) on ranking-buffer rows.

    The policy head alone: get_action_and_value's value and entropy would cost a third more.
    """
    logprob = agent.actor(agent.encoder(obs)).log_softmax(dim=-1).gather(1, actions[:, None])
    return -logprob.mean()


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


class Projection(nn.Module):
    """psi(h) = tanh(LayerNorm(Linear(h))): the bounded metric space of DeePS, [-1, 1]^32."""

    def __init__(self, feature_dim: int, projection_dim: int = 32):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(feature_dim, projection_dim),
            nn.LayerNorm(projection_dim),
            nn.Tanh(),
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h)


def policy_distance(probs_i: torch.Tensor, probs_j: torch.Tensor) -> torch.Tensor:
    """PSM's DIST between the policies: the total variation distance
    D_ij = 1/2 sum_a |pi(a|s_i) - pi(a|s_j)|, in [0, 1]."""
    return 0.5 * (probs_i - probs_j).abs().sum(dim=-1)


def latent_distance(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """d(u, v) = mean_k |u_k - v_k|, the distance of the metric space."""
    return (u - v).abs().mean(dim=-1)


def expected_next_distance(
    probs_i: torch.Tensor, probs_j: torch.Tensor, next_z_i: torch.Tensor, next_z_j: torch.Tensor
) -> torch.Tensor:
    """W_ij = sum_a sum_b pi(a|s_i) pi(b|s_j) d(z'_ia, z'_jb), next_z of shape (B, A, K).

    The expected distance under independent sampling of the two policies' actions (MICo's
    coupling, an upper bound on W1), not the distance of the policy-weighted means (SPEC 9).
    """
    pair_dist = latent_distance(next_z_i[:, :, None, :], next_z_j[:, None, :, :])  # (B, A, A)
    return torch.einsum("ba,bc,bac->b", probs_i, probs_j, pair_dist)


def next_latents(transition_model: TransitionModel, projection: Projection, h: torch.Tensor):
    """z'_ia = psi(T(h_i, a)) for every action a: shape (B, A, K)."""
    batch, num_actions = h.shape[0], transition_model.num_actions
    all_actions = torch.arange(num_actions, device=h.device).repeat(batch)
    next_h = transition_model(h.repeat_interleave(num_actions, dim=0), all_actions)
    return projection(next_h).view(batch, num_actions, -1)


def deeps_target(
    probs: torch.Tensor, next_z: torch.Tensor, gamma: float, perm: torch.Tensor
) -> torch.Tensor:
    """The right side of the PSM recursion (Agarwal et al. 2021) on pairs (i, j = perm(i)):

    target_ij = (1 - gamma) * D_ij + gamma * W_ij,   D the total variation, W of next_z (B, A, K).
    """
    policy_dist = policy_distance(probs, probs[perm])
    next_dist = expected_next_distance(probs, probs[perm], next_z, next_z[perm])
    return (1 - gamma) * policy_dist + gamma * next_dist


def observed_target(
    probs: torch.Tensor, observed_next_z: torch.Tensor, gamma: float, perm: torch.Tensor
) -> torch.Tensor:
    """deeps_target with W_ij estimated by one sample, d(z'_i, z'_j) between the observed next
    states: the rollout drew each action from the policy, independently per state (PPO is
    on-policy), so this is a sample of the independent coupling, with no forward model in it."""
    next_dist = latent_distance(observed_next_z, observed_next_z[perm])
    return (1 - gamma) * policy_distance(probs, probs[perm]) + gamma * next_dist


def deeps_loss(z: torch.Tensor, target: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """DeePS's loss: mean_i (d(z_i, z_j) - target_ij)^2, z = psi(phi(s)); the target is fixed."""
    return (latent_distance(z, z[perm]) - target.detach()).pow(2).mean()


def representation_losses(
    batch: dict[str, torch.Tensor],
    agent: Agent,
    transition_model: TransitionModel,
    projection: Projection,
    gamma: float,
    perm: torch.Tensor,
    aggregating: bool = True,
    target_nets: tuple[TransitionModel, Projection] | None = None,
    observed_next: bool = False,
) -> dict[str, torch.Tensor]:
    """Forward-model loss (always) and DeePS loss (once aggregating) on a minibatch, unweighted;
    batch["h"] is phi(obs) from the PPO loss, so that both losses share one graph. The target's
    next states come from `target_nets` (T, psi), by default the online ones; with
    `observed_next`, from the observed next states instead of T."""
    h = batch["h"]
    with torch.no_grad():
        next_h = agent.encoder(batch["next_obs"])
    pred_next_h = transition_model(h, batch["actions"])
    losses = {"transition_loss": 0.5 * (pred_next_h - next_h).pow(2).mean()}
    if aggregating:
        with torch.no_grad():
            probs = torch.softmax(agent.actor(h), dim=-1)
            target_model, target_projection = target_nets or (transition_model, projection)
            if observed_next:
                target = observed_target(probs, target_projection(next_h), gamma, perm)
            else:
                next_z = next_latents(target_model, target_projection, h)
                target = deeps_target(probs, next_z, gamma, perm)
        losses["deeps_loss"] = deeps_loss(projection(h), target, perm)
    return losses


@torch.no_grad()
def metric_diagnostics(
    batch: dict[str, torch.Tensor],
    agent: Agent,
    transition_model: TransitionModel,
    projection: Projection,
    gamma: float,
    perm: torch.Tensor,
    aggregating: bool = True,
    target_nets: tuple[TransitionModel, Projection] | None = None,
    observed_next: bool = False,
) -> dict[str, torch.Tensor]:
    """The metric's batch means on the pairs of representation_losses (same arguments): learned
    distance, policy distance, the embedding's spread, the next states' distance in psi as T
    predicts them (taken actions) and as observed, and once aggregating the target."""
    h = batch["h"]
    probs = torch.softmax(agent.actor(h), dim=-1)
    z = projection(h)
    predicted_next_z = projection(transition_model(h, batch["actions"]))
    observed_next_z = projection(agent.encoder(batch["next_obs"]))
    metric = {
        "learned_distance": latent_distance(z, z[perm]).mean(),
        "policy_distance": policy_distance(probs, probs[perm]).mean(),
        "embedding_std": z.std(dim=0).mean(),
        # A T that draws next states together (predicted < observed) shrinks the fixed point.
        "predicted_next_distance": latent_distance(predicted_next_z, predicted_next_z[perm]).mean(),
        "observed_next_distance": latent_distance(observed_next_z, observed_next_z[perm]).mean(),
    }
    if aggregating:
        target_model, target_projection = target_nets or (transition_model, projection)
        if observed_next:
            observed_z = target_projection(agent.encoder(batch["next_obs"]))
            metric["target"] = observed_target(probs, observed_z, gamma, perm).mean()
        else:
            next_z = next_latents(target_model, target_projection, h)
            metric["target"] = deeps_target(probs, next_z, gamma, perm).mean()
    return metric


def soft_update(net: nn.Module, target_net: nn.Module, tau: float) -> None:
    """Polyak averaging: target <- tau * online + (1 - tau) * target."""
    with torch.no_grad():
        targets = list(target_net.parameters())
        if targets:  # a module without parameters (nn.Identity) has nothing to move
            torch._foreach_lerp_(targets, list(net.parameters()), tau)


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
    # DeePS: forward model and projection, trained with the agent by one optimizer.
    transition_model = TransitionModel(args.feature_dim, num_actions, args.transition_hidden_dim)
    projection = Projection(args.feature_dim, args.projection_dim)
    transition_model, projection = transition_model.to(device), projection.to(device)
    params = [*agent.parameters(), *transition_model.parameters(), *projection.parameters()]
    # The target's next-state term W: online T and psi, or slowly moving copies (as MICo's
    # target network), so that shrinking psi does not shrink its own target at once.
    polyak = args.deeps_target_tau < 1.0
    target_nets = (copy.deepcopy(transition_model), copy.deepcopy(projection)) if polyak else None
    observed_next = args.deeps_next_states == "observed"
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

    # RAPID: ranking buffer, fed with each finished episode's (observation, action) rows.
    coefs = (args.return_score_coef, args.local_score_coef, args.global_score_coef)
    ranking_buffer = RankingBuffer(args.ranking_buffer_size, obs_dim, coefs, args.seed)
    episode_obs = [[] for _ in range(args.num_envs)]
    episode_actions = [[] for _ in range(args.num_envs)]

    # Rollout storage in numpy (the steps run no torch op), converted once per rollout.
    obs = np.zeros((args.num_steps, args.num_envs, obs_dim), dtype=np.float32)
    actions = np.zeros((args.num_steps, args.num_envs), dtype=np.int64)
    rewards = np.zeros((args.num_steps, args.num_envs), dtype=np.float32)
    episode_ends = np.zeros((args.num_steps, args.num_envs), dtype=np.float32)
    # The representation losses need each step's real next observation (the final one at ends).
    next_obs_buf = np.zeros((args.num_steps, args.num_envs, obs_dim), dtype=np.float32)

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
        finished_episodes = 0
        # DeePS: RAPID (imitation, ranking) until the switch, state aggregation after it.
        aggregating = global_step >= args.aggregation_start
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
            for i in range(args.num_envs):
                episode_obs[i].append(next_obs[i])
                episode_actions[i].append(action[i])
            next_obs, reward, terminations, truncations, infos = train_envs.step(action)
            ended = terminations | truncations
            reward = reward.astype(np.float32)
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
                # RAPID: rank the finished episode into the buffer (before the switch only).
                episode_rows = np.stack(episode_obs[i]), np.array(episode_actions[i])
                episode_obs[i], episode_actions[i] = [], []
                if not aggregating:
                    ranking_buffer.insert(*episode_rows, float(episode["r"][i]))
                    finished_episodes += 1
            if stop.signal:
                break
        if stop.signal:  # a rollout cut short is not learned from
            break

        # log pi_old(a|s) and V_old(s) of the whole rollout in one batched forward.
        b_obs = torch.as_tensor(obs.reshape((-1, obs_dim)), device=device)
        b_actions = torch.as_tensor(actions.reshape(-1), device=device)
        b_next_obs = torch.as_tensor(next_obs_buf.reshape((-1, obs_dim)), device=device)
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
                # DeePS: forward model always; the DeePS loss once aggregating.
                batch = {"h": h, "actions": b_actions[mb_inds], "next_obs": b_next_obs[mb_inds]}
                perm = torch.randperm(len(mb_inds), device=device)
                # The metric's diagnostics take the losses' arguments.
                repr_args = (batch, agent, transition_model, projection, args.gamma, perm)
                repr_args += (aggregating, target_nets, observed_next)
                repr_losses = representation_losses(*repr_args)
                terms = {
                    "rl_loss": loss,
                    "transition_loss": args.transition_coef * repr_losses["transition_loss"],
                }
                if aggregating:
                    terms["deeps_loss"] = args.deeps_coef * repr_losses["deeps_loss"]
                # Diagnostics: what each term pulls on phi, on one minibatch per measured iteration;
                # the metric's means on the iteration's last minibatch (logged once per iteration).
                if measure and _epoch == 0 and start == 0:
                    grad_norms = encoder_grad_norms(terms, agent.encoder)
                if _epoch == args.update_epochs - 1 and start + minibatch_size == batch_size:
                    metric = metric_diagnostics(*repr_args)
                loss = sum(terms.values())
                optimizer.zero_grad()
                loss.backward()
                clip_grad_norm(params, args.max_grad_norm)
                optimizer.step()
                if polyak:
                    soft_update(transition_model, target_nets[0], args.deeps_target_tau)
                    soft_update(projection, target_nets[1], args.deeps_target_tau)

        # RAPID: imitate the ranking buffer, `imitation_steps` per finished episode (no clipping).
        for _ in range(args.imitation_steps * finished_episodes):
            rows_obs, rows_actions = ranking_buffer.sample(args.imitation_batch_size)
            il_loss = imitation_loss(
                agent,
                torch.as_tensor(rows_obs, device=device),
                torch.as_tensor(rows_actions, device=device),
            )
            optimizer.zero_grad()
            il_loss.backward()
            optimizer.step()

        y_pred, y_true = values.reshape(-1), returns.reshape(-1)
        var_y = np.var(y_true)
        explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
        losses = {**ppo_stats, **repr_losses}
        if finished_episodes and args.imitation_steps:
            losses["imitation_loss"] = il_loss
        logged = check_finite(losses, global_step)
        for name, value in logged.items():
            writer.add_scalar(f"losses/{name}", value, global_step)
        writer.add_scalar("losses/clipfrac", torch.stack(clipfracs).mean().item(), global_step)
        writer.add_scalar("losses/explained_variance", explained_var, global_step)
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("charts/SPS", global_step / (time.time() - start_time), global_step)
        writer.add_scalar("charts/phase", float(aggregating), global_step)
        if train_returns:
            writer.add_scalar("charts/train_return", np.mean(train_returns), global_step)
        if len(ranking_buffer):
            writer.add_scalar(
                "charts/ranking_buffer_score", ranking_buffer.scores.mean(), global_step
            )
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
        nets = {"agent": agent, "transition_model": transition_model, "projection": projection}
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
