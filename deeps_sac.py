"""SAC + Deep Policy Similarities (DeePS), the paper's method, on the noisy sparse cart-pole or any Box-action env.

Paper: "Deep Policy Similarities" (DeePS), section "Deep policy similarities" and the DeePS rows
(and the projection / normalize / none ablation) of Tables 2 and 3. DeePS is DBC with the
reward-based bisimulation metric replaced by the policy similarity metric (PSM, Agarwal et al.
2021): latent distances follow how differently the policy acts in two states plus the distance
between the states the policy leads to, the latter estimated with the learned forward model.
Relative to `dbc_sac.py`: no reward decoder, the policy distance, the forward model evaluated at
the policy's own action, and a tanh projection psi that bounds the metric space.
Spec: SPEC.md sections 1, 2.1, 3, 4 and 5.

Run:
    python deeps_sac.py --noise 0.1 --seed 3
    python deeps_sac.py --noise 0.1 --intrinsic-reward --latent-constraint normalize
    python deeps_sac.py --sparsity 1.0 --randomize-rewards \
        --hidden-dim 128 --batch-size 1024 --lr-decay 0.99        # experiment 2
    python deeps_sac.py --env-id Pendulum-v1 --noise-dims 8 --noise 1.0
    python deeps_sac.py --eval-model runs/RUN/model.pt --capture-video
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
from collections import defaultdict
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

    # Environment (SPEC 2.1)
    env_id: str = envs.CARTPOLE_ID
    """the env: the paper's cart-pole, or any gymnasium env with Box observations and actions"""
    noise: float = 0.0
    """sigma of the N(0, sigma^2) noise in each extra observation dimension"""
    noise_dims: int = 8
    """number of extra noise dimensions appended to the env's observation"""
    sparsity: float = 0.01
    """cart-pole only: relative size rho of the rewarded region, in (0, 1]; 1 is the dense reward"""
    randomize_rewards: bool = False
    """cart-pole only: each rewarded step pays u ~ U(0.5, 1.5) (experiment 2)"""

    # Algorithm (SPEC 3)
    total_timesteps: int = 50_000
    """total environment steps"""
    learning_starts: int = 1_000
    """random-action steps before learning; then as many updates at once, then 1 per step"""
    initial_burst: bool = True
    """make `learning_starts` updates at once when learning starts (the paper's cart-pole protocol; a standard SAC has none)"""
    buffer_size: int = 50_000
    """replay buffer capacity"""
    batch_size: int = 512
    """minibatch size of every update"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """Polyak rate of the target critic and target encoder"""
    target_network_frequency: int = 2
    """target networks are updated every this many updates"""
    policy_frequency: int = 2
    """actor and alpha are updated every this many updates"""
    q_lr: float = 1e-3
    """learning rate of the critic and encoder"""
    policy_lr: float = 1e-3
    """learning rate of the actor"""
    alpha_lr: float = 1e-3
    """learning rate of the entropy temperature"""
    init_alpha: float = 0.01
    """initial entropy temperature alpha"""
    autotune: bool = True
    """tune alpha towards the target entropy -|A|"""
    feature_dim: int = 50
    """width of the encoder phi and of its output"""
    hidden_dim: int = 256
    """width of the actor and Q-head hidden layers (experiment 2: 128)"""
    log_std_min: float = -10.0
    """floor of the policy's log sigma (the SAC authors' code; CleanRL's SAC uses -5)"""
    lr_decay: float = 1.0
    """every learning rate is multiplied by this every 1,000 environment steps (experiment 2: 0.99)"""
    eval_frequency: int = 2_000
    """evaluate every this many environment steps (and at the end)"""
    eval_episodes: int = 10
    """episodes per evaluation, run as one batched vector env with action tanh(mean)"""
    log_frequency: int = 100
    """losses are logged (and checked for NaN) every this many updates"""

    # DeePS (SPEC 5)
    deeps_coef: float = 0.5
    """weight of the DeePS loss in the representation loss"""
    transition_coef: float = 1.0
    """weight of the forward-model loss in the representation loss"""
    encoder_lr: float = 1e-3
    """learning rate of the representation optimizer (encoder and projection)"""
    model_lr: float = 1e-3
    """learning rate of the forward model"""
    transition_hidden_dim: int = 512
    """hidden width of the forward model"""
    projection_dim: int = 32
    """output width of the projection psi (the metric space is [-1, 1]^projection_dim)"""
    deeps_target_tau: float = 1.0
    """the target's next states use Polyak copies of T and psi, moved this far with the critic's targets; 1: the online T and psi"""
    intrinsic_reward: bool = False
    """the stored reward adds coef * min(forward-model error, cap) (never in evaluation)"""
    intrinsic_coef: float = 2.0
    """scale of the intrinsic reward (Kemertas & Aumentado-Armstrong 2021)"""
    intrinsic_cap: float = 0.1
    """cap of the forward-model error in the intrinsic reward"""
    latent_constraint: Literal["projection", "normalize", "none"] = "projection"
    """projection: the metric lives in psi(h); normalize: on h, phi(s) and T's output kept in the L2 ball of radius sqrt(feature_dim); none: on raw h"""


def check_args(args: Args) -> list[str]:
    """Every invalid flag value, as messages that name the flag and its allowed values (each
    numeric flag has a rule); for another env than the cart-pole, whether it can run here."""
    rules = {
        "noise": (lambda v: 0.0 <= v < math.inf, "be a finite number >= 0"),
        "noise_dims": NON_NEGATIVE,
        "sparsity": (lambda v: 0.0 < v <= 1.0, "lie in (0, 1]"),
        "total_timesteps": POSITIVE,
        "learning_starts": (
            lambda v: 0 <= v <= args.total_timesteps,
            "lie in 0 .. --total-timesteps",
        ),
        "buffer_size": POSITIVE,
        "batch_size": POSITIVE,
        "gamma": (lambda v: 0.0 <= v < 1.0, "lie in [0, 1)"),
        "tau": UNIT_INTERVAL,
        "target_network_frequency": POSITIVE,
        "policy_frequency": POSITIVE,
        "q_lr": POSITIVE,
        "policy_lr": POSITIVE,
        "alpha_lr": POSITIVE,
        "init_alpha": POSITIVE,
        "feature_dim": POSITIVE,
        "hidden_dim": POSITIVE,
        "log_std_min": (lambda v: -math.inf < v < 2.0, "be a finite number < 2 (LOG_STD_MAX)"),
        "lr_decay": POSITIVE,
        "eval_frequency": POSITIVE,
        "eval_episodes": POSITIVE,
        "log_frequency": POSITIVE,
        "deeps_coef": NON_NEGATIVE,
        "transition_coef": NON_NEGATIVE,
        "encoder_lr": POSITIVE,
        "model_lr": POSITIVE,
        "transition_hidden_dim": POSITIVE,
        "projection_dim": POSITIVE,
        "deeps_target_tau": (lambda v: 0.0 < v <= 1.0, "lie in (0, 1]"),
        "intrinsic_coef": NON_NEGATIVE,
        "intrinsic_cap": NON_NEGATIVE,
    }
    errors = invalid_flags(args, rules)
    if args.env_id == envs.CARTPOLE_ID:
        return errors
    cartpole_only = {
        "sparsity": args.sparsity != Args.sparsity,
        "randomize-rewards": args.randomize_rewards,
    }
    errors += [
        f"--{f} applies to {envs.CARTPOLE_ID} only" for f, set_ in cartpole_only.items() if set_
    ]
    try:
        env = gym.make(args.env_id)
    except (gym.error.Error, ImportError) as error:
        return [*errors, f"--env-id {args.env_id}: {error}"]
    obs_space, action_space = env.observation_space, env.action_space
    env.close()
    if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1):
        errors.append(f"--env-id {args.env_id}: needs a flat Box observation, has {obs_space}")
    bounded = isinstance(action_space, gym.spaces.Box) and action_space.is_bounded()
    if not (bounded and len(action_space.shape) == 1):
        errors.append(f"--env-id {args.env_id}: needs a bounded Box action, has {action_space}")
    return errors


def make_env(args: Args, evaluation: bool = False, render_mode: Optional[str] = None) -> gym.Env:
    """The training env or the evaluation env (the cart-pole's: dense reward, same noise; any
    other env's: itself), with --noise-dims distractor dimensions and actions in [-1, 1]."""
    if args.env_id == envs.CARTPOLE_ID and evaluation:
        env = envs.make_eval_cartpole(args.noise, args.noise_dims, render_mode)
    elif args.env_id == envs.CARTPOLE_ID:
        sparsity, noise, noise_dims = args.sparsity, args.noise, args.noise_dims
        env = envs.make_cartpole(sparsity, noise, noise_dims, args.randomize_rewards, render_mode)
    else:
        env = gym.make(args.env_id, render_mode=render_mode)
        # the actor's tanh range, [-1, 1], onto the env's action bounds
        env = gym.wrappers.RescaleAction(env, np.float32(-1), np.float32(1))
        env = envs.DistractorDimensions(env, args.noise, args.noise_dims)
    return gym.wrappers.RecordEpisodeStatistics(env)


def layer_init(layer: nn.Linear) -> nn.Linear:
    """Orthogonal weights, zero bias (SPEC 3)."""
    nn.init.orthogonal_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class Encoder(nn.Module):
    """phi: obs -> 50 -> 50 -> 50 -> 50, LeakyReLU between, no activation at the end."""

    def __init__(self, obs_dim: int, feature_dim: int = 50, max_norm: Optional[float] = None):
        super().__init__()
        self.max_norm = max_norm
        self.net = nn.Sequential(
            layer_init(nn.Linear(obs_dim, feature_dim)),
            nn.LeakyReLU(),
            layer_init(nn.Linear(feature_dim, feature_dim)),
            nn.LeakyReLU(),
            layer_init(nn.Linear(feature_dim, feature_dim)),
            nn.LeakyReLU(),
            layer_init(nn.Linear(feature_dim, feature_dim)),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        h = self.net(obs)
        return h if self.max_norm is None else ball_normalize(h, self.max_norm)


class QNetwork(nn.Module):
    """One Q-head on [phi(s), a]: hidden-hidden ReLU MLP -> 1."""

    def __init__(self, feature_dim: int, action_dim: int, hidden_dim: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            layer_init(nn.Linear(feature_dim + action_dim, hidden_dim)),
            nn.ReLU(inplace=True),
            layer_init(nn.Linear(hidden_dim, hidden_dim)),
            nn.ReLU(inplace=True),
            layer_init(nn.Linear(hidden_dim, 1)),
        )

    def forward(self, h: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([h, a], dim=1))


LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0


class Actor(nn.Module):
    """Squashed Gaussian policy on phi(s): hidden-hidden ReLU -> mean, log sigma in
    [log_std_min, 2]."""

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        hidden_dim: int = 256,
        log_std_min: float = LOG_STD_MIN,
    ):
        super().__init__()
        self.log_std_min = log_std_min
        self.trunk = nn.Sequential(
            layer_init(nn.Linear(feature_dim, hidden_dim)),
            nn.ReLU(inplace=True),
            layer_init(nn.Linear(hidden_dim, hidden_dim)),
            nn.ReLU(inplace=True),
        )
        self.fc_mean = layer_init(nn.Linear(hidden_dim, action_dim))
        self.fc_logstd = layer_init(nn.Linear(hidden_dim, action_dim))

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.trunk(h)
        log_std = torch.tanh(self.fc_logstd(x))
        log_std = self.log_std_min + 0.5 * (LOG_STD_MAX - self.log_std_min) * (log_std + 1)
        return self.fc_mean(x), log_std

    def get_action(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A reparameterized sample tanh(u), its log-probability (B, 1), and tanh(mean)."""
        mean, log_std = self(h)
        # validate_args=False: the argument checks cost time here and host syncs on a GPU
        normal = torch.distributions.Normal(mean, log_std.exp(), validate_args=False)
        x_t = normal.rsample()
        action = torch.tanh(x_t)
        # Change of variables for the tanh squashing (Haarnoja et al. 2018, appendix C).
        log_prob = normal.log_prob(x_t) - torch.log(1 - action.pow(2) + 1e-6)
        return action, log_prob.sum(1, keepdim=True), torch.tanh(mean)


def ball_normalize(x: torch.Tensor, radius: float) -> torch.Tensor:
    """Rescales the rows of x that lie outside the L2 ball of `radius` onto its surface.

    Kemertas & Aumentado-Armstrong 2021; DeePS's normalize ablation uses radius sqrt(feature_dim),
    where the mean absolute difference between two points is at most 2, the bound of the metric.
    """
    norm = x.norm(dim=-1, keepdim=True)
    return x * torch.clamp(radius / norm.clamp_min(1e-12), max=1.0)


class TransitionModel(nn.Module):
    """Deterministic forward model T(h, a) -> h': Linear -> LayerNorm -> ReLU -> Linear (DBC)."""

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        hidden_dim: int = 512,
        max_norm: Optional[float] = None,
    ):
        super().__init__()
        self.max_norm = max_norm
        self.net = nn.Sequential(
            nn.Linear(feature_dim + action_dim, hidden_dim),
            nn.LayerNorm(hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, feature_dim),
        )

    def forward(self, h: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        next_h = self.net(torch.cat([h, a], dim=1))
        return next_h if self.max_norm is None else ball_normalize(next_h, self.max_norm)


class Projection(nn.Module):
    """psi(h) = tanh(LayerNorm(Linear(h))) in [-1, 1]^32, the paper's bounded metric space (in
    place of the ball); the LayerNorm (SPEC 5, Decision) keeps tanh from saturating."""

    def __init__(self, feature_dim: int, projection_dim: int = 32):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(feature_dim, projection_dim),
            nn.LayerNorm(projection_dim),
            nn.Tanh(),
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h)


def policy_distance(mean_i: torch.Tensor, mean_j: torch.Tensor) -> torch.Tensor:
    """PSM's DIST between deterministic actions: mean_k |tanh(mu_i)_k - tanh(mu_j)_k|, in [0, 2]."""
    return (torch.tanh(mean_i) - torch.tanh(mean_j)).abs().mean(dim=-1)


def latent_distance(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """d(u, v) = mean_k |u_k - v_k|, the distance of the metric space."""
    return (u - v).abs().mean(dim=-1)


def deeps_target(
    policy_next_z: torch.Tensor, policy_dist: torch.Tensor, gamma: float, perm: torch.Tensor
) -> torch.Tensor:
    """The right side of the PSM recursion (Agarwal et al. 2021) on pairs (i, j = perm(i)):

        target_ij = (1 - gamma) * D_ij + gamma * d(z'_i, z'_j),
    z' = psi(T(phi(s), tanh mu(phi(s)))) the next state under the policy, D the policy distance.
    The (1 - gamma, gamma) weights keep the fixed point within max D = 2.
    """
    return (1 - gamma) * policy_dist + gamma * latent_distance(policy_next_z, policy_next_z[perm])


def deeps_loss(z: torch.Tensor, target: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """DeePS's loss: mean_i (d(z_i, z_j) - target_ij)^2, z = psi(phi(s)); the target is fixed."""
    return (latent_distance(z, z[perm]) - target.detach()).pow(2).mean()


def policy_target(
    h: torch.Tensor,
    transition_model: TransitionModel,
    projection: nn.Module,
    actor: Actor,
    gamma: float,
    perm: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """DeePS's target on the pairs of h and its policy distance D_ij (call without gradient)."""
    mean, _ = actor(h)
    policy_dist = policy_distance(mean, mean[perm])
    # The next state under the policy's own action, not the buffer's (SPEC 5, Decision).
    policy_next_z = projection(transition_model(h, torch.tanh(mean)))
    return deeps_target(policy_next_z, policy_dist, gamma, perm), policy_dist


def representation_losses(
    batch: dict[str, torch.Tensor],
    encoder: Encoder,
    transition_model: TransitionModel,
    projection: nn.Module,
    actor: Actor,
    gamma: float,
    perm: torch.Tensor,
    target_nets: tuple[TransitionModel, nn.Module] | None = None,
) -> dict[str, torch.Tensor]:
    """DeePS's loss and the forward-model loss on a batch, unweighted. The target's next states
    come from `target_nets` (T, psi), by default the online ones."""
    h = encoder(batch["obs"])
    with torch.no_grad():
        next_h = encoder(batch["next_obs"])
        target_model, target_projection = target_nets or (transition_model, projection)
        target, _ = policy_target(h, target_model, target_projection, actor, gamma, perm)
    pred_next_h = transition_model(h, batch["actions"])  # T is trained on the buffer's actions
    return {
        "deeps_loss": deeps_loss(projection(h), target, perm),
        "transition_loss": 0.5 * (pred_next_h - next_h).pow(2).mean(),
    }


@torch.no_grad()
def metric_diagnostics(
    batch: dict[str, torch.Tensor],
    encoder: Encoder,
    transition_model: TransitionModel,
    projection: nn.Module,
    actor: Actor,
    gamma: float,
    perm: torch.Tensor,
    target_nets: tuple[TransitionModel, nn.Module] | None = None,
) -> dict[str, torch.Tensor]:
    """The metric's batch means on the pairs of representation_losses (same arguments): learned
    distance, target, policy distance, the embedding's spread, and the next states' distance in
    psi as T predicts them (buffer actions) and as observed (diagnostics)."""
    h = encoder(batch["obs"])
    target_model, target_projection = target_nets or (transition_model, projection)
    target, policy_dist = policy_target(h, target_model, target_projection, actor, gamma, perm)
    z = projection(h)
    predicted_next_z = projection(transition_model(h, batch["actions"]))
    observed_next_z = projection(encoder(batch["next_obs"]))
    return {
        "learned_distance": latent_distance(z, z[perm]).mean(),
        "target": target.mean(),
        "policy_distance": policy_dist.mean(),
        "embedding_std": z.std(dim=0).mean(),
        # A T that draws next states together (predicted < observed) shrinks the fixed point.
        "predicted_next_distance": latent_distance(predicted_next_z, predicted_next_z[perm]).mean(),
        "observed_next_distance": latent_distance(observed_next_z, observed_next_z[perm]).mean(),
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


@torch.no_grad()
def intrinsic_reward(
    encoder: Encoder,
    transition_model: TransitionModel,
    obs: torch.Tensor,
    actions: torch.Tensor,
    next_obs: torch.Tensor,
    coef: float = 2.0,
    cap: float = 0.1,
) -> torch.Tensor:
    """coef * min(0.5 * mean_k (T(phi(s), a) - phi(s'))_k^2, cap): in [0, 0.2] by default.

    Kemertas & Aumentado-Armstrong 2021: the forward model's error as an exploration bonus.
    """
    error = 0.5 * (transition_model(encoder(obs), actions) - encoder(next_obs)).pow(2).mean(dim=1)
    return coef * error.clamp(max=cap)


class ReplayBuffer:
    """Fixed-size FIFO of transitions in numpy arrays; ``sample`` returns torch tensors."""

    def __init__(
        self, capacity: int, obs_dim: int, action_dim: int, device: torch.device, seed: int
    ):
        self.capacity, self.device, self.size, self.pos = capacity, device, 0, 0
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros((capacity, action_dim), dtype=np.float32)
        self.rewards = np.zeros((capacity, 1), dtype=np.float32)
        self.dones = np.zeros((capacity, 1), dtype=np.float32)
        self.rng = np.random.default_rng(seed)

    def add(self, obs, next_obs, action, reward: float, done: bool) -> None:
        i = self.pos
        self.obs[i], self.next_obs[i], self.actions[i] = obs, next_obs, action
        self.rewards[i, 0], self.dones[i, 0] = reward, float(done)
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        idx = self.rng.integers(0, self.size, size=batch_size)
        names = ("obs", "next_obs", "actions", "rewards", "dones")
        return {k: torch.as_tensor(getattr(self, k)[idx], device=self.device) for k in names}


def soft_update(net: nn.Module, target_net: nn.Module, tau: float) -> None:
    """Polyak averaging: target <- tau * online + (1 - tau) * target."""
    with torch.no_grad():
        targets = list(target_net.parameters())
        if targets:  # a module without parameters (nn.Identity) has nothing to move
            torch._foreach_lerp_(targets, list(net.parameters()), tau)


def critic_losses(
    data: dict[str, torch.Tensor],
    encoder: Encoder,
    qf1: QNetwork,
    qf2: QNetwork,
    encoder_target: Encoder,
    qf1_target: QNetwork,
    qf2_target: QNetwork,
    actor: Actor,
    alpha: torch.Tensor,
    gamma: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """SAC's critic loss (SPEC 3): MSE of each Q-head to the soft target, with no gradient in
        y = r + gamma * (1 - done) * (min_k Q_k'(phi'(s'), a') - alpha * log pi(a'|s')),
    a' ~ pi(.|phi(s')) on the online encoder, Q_k' and phi' the target copies. Time-limit ends
    are stored with done = 0, so y bootstraps through them. Returns the two head losses,
    Q_1(phi(s), a) and phi(s) (both with gradient).
    """
    with torch.no_grad():
        # Next action from the actor on the online phi(s'); target heads read the target encoder.
        next_actions, next_log_pi, _ = actor.get_action(encoder(data["next_obs"]))
        next_h_target = encoder_target(data["next_obs"])
        qf1_next_target = qf1_target(next_h_target, next_actions)
        qf2_next_target = qf2_target(next_h_target, next_actions)
        min_qf_next_target = torch.min(qf1_next_target, qf2_next_target) - alpha * next_log_pi
        next_q_value = data["rewards"] + (1 - data["dones"]) * gamma * min_qf_next_target
    h = encoder(data["obs"])
    qf1_a_values = qf1(h, data["actions"])
    qf2_a_values = qf2(h, data["actions"])
    qf1_loss = F.mse_loss(qf1_a_values, next_q_value)
    qf2_loss = F.mse_loss(qf2_a_values, next_q_value)
    return qf1_loss, qf2_loss, qf1_a_values, h


def actor_and_alpha_losses(
    obs: torch.Tensor,
    encoder: Encoder,
    actor: Actor,
    qf1: QNetwork,
    qf2: QNetwork,
    alpha: torch.Tensor,
    log_alpha: torch.Tensor,
    target_entropy: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """SAC's actor and temperature losses (SPEC 3), a ~ pi(.|phi(s)) reparameterized:
    actor: mean(alpha * log pi(a|s) - min_k Q_k(phi(s), a)), phi(s) without gradient;
    alpha: mean(-exp(log_alpha) * (log pi(a|s) + target_entropy)), log pi without gradient.
    """
    with torch.no_grad():
        h_actor = encoder(obs)  # the actor's input carries no gradient
    pi, log_pi, _ = actor.get_action(h_actor)
    # The heads' weights get no gradient here (only the actor is stepped): skipping it saves
    # a third of the heads' backward pass.
    q_params = [*qf1.parameters(), *qf2.parameters()]
    for p in q_params:
        p.requires_grad_(False)
    min_qf_pi = torch.min(qf1(h_actor, pi), qf2(h_actor, pi))
    for p in q_params:
        p.requires_grad_(True)
    actor_loss = (alpha * log_pi - min_qf_pi).mean()
    alpha_loss = (-log_alpha.exp() * (log_pi.detach() + target_entropy)).mean()
    return actor_loss, alpha_loss


@torch.no_grad()
def evaluate(
    encoder: Encoder, actor: Actor, eval_envs: gym.vector.VectorEnv, seed: int, device
) -> np.ndarray:
    """Returns of one deterministic episode (action tanh(mean)) in each of the eval envs."""
    obs, _ = eval_envs.reset(seed=seed)
    returns = np.zeros(eval_envs.num_envs)
    running = np.ones(eval_envs.num_envs, dtype=bool)
    while running.any():
        mean, _ = actor(encoder(torch.as_tensor(obs, device=device)))  # no sampling: no RNG draw
        obs, rewards, terminations, truncations, _ = eval_envs.step(torch.tanh(mean).cpu().numpy())
        returns += rewards * running
        running &= ~(terminations | truncations)
    return returns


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

    env = make_env(args)
    eval_envs = gym.vector.SyncVectorEnv(
        [lambda: make_env(args, evaluation=True)] * args.eval_episodes
    )
    if args.capture_video:  # one more deterministic episode per evaluation, recorded
        video_folder = os.path.join(run_path, "videos")
        video_envs = gym.vector.SyncVectorEnv(
            [
                lambda: gym.wrappers.RecordVideo(
                    make_env(args, True, "rgb_array"),
                    video_folder,
                    lambda _: True,
                    name_prefix="eval",
                )
            ]
        )
    env.action_space.seed(args.seed)
    obs_dim, action_dim = env.observation_space.shape[0], env.action_space.shape[0]

    max_norm = math.sqrt(args.feature_dim) if args.latent_constraint == "normalize" else None
    encoder = Encoder(obs_dim, args.feature_dim, max_norm).to(device)
    qf1 = QNetwork(args.feature_dim, action_dim, args.hidden_dim).to(device)
    qf2 = QNetwork(args.feature_dim, action_dim, args.hidden_dim).to(device)
    actor = Actor(args.feature_dim, action_dim, args.hidden_dim, args.log_std_min).to(device)
    encoder_target = Encoder(obs_dim, args.feature_dim, max_norm).to(device)
    qf1_target = QNetwork(args.feature_dim, action_dim, args.hidden_dim).to(device)
    qf2_target = QNetwork(args.feature_dim, action_dim, args.hidden_dim).to(device)
    encoder_target.load_state_dict(encoder.state_dict())
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    # The encoder is trained by the critic loss (Kemertas & Aumentado-Armstrong 2021).
    # fused=True: one kernel for all of an optimizer's tensors (the same update up to rounding)
    q_optimizer = optim.Adam(
        [*encoder.parameters(), *qf1.parameters(), *qf2.parameters()], lr=args.q_lr, fused=True
    )
    actor_optimizer = optim.Adam(actor.parameters(), lr=args.policy_lr, fused=True)
    target_entropy = -float(action_dim)
    log_alpha = torch.tensor([math.log(args.init_alpha)], device=device, requires_grad=True)
    alpha = log_alpha.detach().exp()
    a_optimizer = optim.Adam([log_alpha], lr=args.alpha_lr, fused=True)
    # DeePS: forward model and projection; the representation loss has its own optimizers.
    transition_model = TransitionModel(
        args.feature_dim, action_dim, args.transition_hidden_dim, max_norm
    ).to(device)
    projection = (
        Projection(args.feature_dim, args.projection_dim).to(device)
        if args.latent_constraint == "projection"
        else nn.Identity()
    )
    encoder_optimizer = optim.Adam(
        [*encoder.parameters(), *projection.parameters()], lr=args.encoder_lr, fused=True
    )
    model_optimizer = optim.Adam(transition_model.parameters(), lr=args.model_lr, fused=True)
    # The target's next states: online T and psi, or slowly moving copies (as MICo's target
    # network), so that shrinking psi does not shrink its own target at once.
    polyak = args.deeps_target_tau < 1.0
    target_nets = (copy.deepcopy(transition_model), copy.deepcopy(projection)) if polyak else None
    optimizers = [q_optimizer, actor_optimizer, a_optimizer, encoder_optimizer, model_optimizer]

    if args.eval_model:  # evaluate the saved networks (and record them), no training
        encoder.load_state_dict(saved["encoder"])
        actor.load_state_dict(saved["actor"])
        eval_seed = envs.eval_seed(args.seed, 0, args.eval_episodes)
        eval_returns = evaluate(encoder, actor, eval_envs, eval_seed, device)
        if args.capture_video:
            evaluate(encoder, actor, video_envs, eval_seed, device)
            video_envs.close()
        writer.add_scalar("eval/episodic_return", eval_returns.mean(), 0)
        writer.close()
        print(
            f"{args.eval_model}: eval return {eval_returns.mean():.1f} ({eval_returns.std():.1f}) "
            f"over {len(eval_returns)} episodes; {run_path}"
        )
        sys.exit(0)

    rb = ReplayBuffer(args.buffer_size, obs_dim, action_dim, device, args.seed)
    start_time, eval_time = time.time(), 0.0
    num_updates, eval_count, last_eval, eval_history = 0, 0, float("nan"), []
    episode_intrinsic = 0.0  # the intrinsic reward summed over the current episode
    logged: dict[str, float] = {}
    diverged = None  # why the run ended early: a loss became NaN or infinite
    diagnostics: dict[str, list[tuple[int, float]]] = defaultdict(list)  # summary.json medians
    actor_loss = alpha_loss = torch.zeros((), device=device)  # logged before the first actor update
    eval_returns = np.full(args.eval_episodes, np.nan)  # until the first evaluation
    progress = tqdm(
        total=args.total_timesteps,
        disable=None if args.progress_bar else True,  # None: shown when stderr is a terminal
        dynamic_ncols=True,
        desc=run_name[:40],
    )

    obs, _ = env.reset(seed=args.seed)
    for global_step in range(1, args.total_timesteps + 1):
        # ALGO LOGIC: act (uniform random before learning starts)
        if global_step <= args.learning_starts:
            action = env.action_space.sample()
        else:
            with torch.no_grad():
                action, _, _ = actor.get_action(
                    encoder(torch.as_tensor(obs, device=device).unsqueeze(0))
                )
            action = action[0].cpu().numpy()
        next_obs, reward, termination, truncation, info = env.step(action)
        if args.intrinsic_reward:
            # DeePS + ir: the forward model's error, computed at collection time (training only).
            transition = [
                torch.as_tensor(x, device=device).unsqueeze(0) for x in (obs, action, next_obs)
            ]
            bonus = intrinsic_reward(
                encoder, transition_model, *transition, args.intrinsic_coef, args.intrinsic_cap
            ).item()
            reward, episode_intrinsic = reward + bonus, episode_intrinsic + bonus

        # Time-limit ends are not terminal: the critic bootstraps through them (SPEC 3).
        rb.add(obs, next_obs, action, reward, termination)
        obs = next_obs
        if termination or truncation:
            writer.add_scalar("charts/episodic_return", info["episode"]["r"], global_step)
            writer.add_scalar("charts/episodic_length", info["episode"]["l"], global_step)
            if args.intrinsic_reward:
                writer.add_scalar(
                    "charts/intrinsic_reward", episode_intrinsic / info["episode"]["l"], global_step
                )
                episode_intrinsic = 0.0
            obs, _ = env.reset()

        if global_step % 1000 == 0 and args.lr_decay != 1.0:
            for optimizer in optimizers:
                for group in optimizer.param_groups:
                    group["lr"] *= args.lr_decay

        # ALGO LOGIC: training (a burst of `learning_starts` updates, then 1 per step)
        if global_step >= args.learning_starts:
            burst = 1
            if global_step == args.learning_starts and args.initial_burst:
                burst = args.learning_starts
            for update in range(burst):
                if stop.signal:
                    break
                if burst > 1 and update % 50 == 0:  # the bar's step count stands still here
                    progress.set_postfix_str(f"initial updates {update}/{burst}")
                num_updates += 1
                log_now = num_updates % args.log_frequency == 0
                data = rb.sample(args.batch_size)
                qf1_loss, qf2_loss, qf1_a_values, h = critic_losses(
                    data,
                    encoder,
                    qf1,
                    qf2,
                    encoder_target,
                    qf1_target,
                    qf2_target,
                    actor,
                    alpha,
                    args.gamma,
                )
                qf_loss = qf1_loss + qf2_loss
                if log_now:  # diagnostics: what each loss term pulls on phi
                    grad_norms = encoder_grad_norms({"rl_loss": qf_loss}, encoder)
                q_optimizer.zero_grad()
                qf_loss.backward()
                q_optimizer.step()

                # DeePS: representation step, 0.5 * DeePS loss + forward model.
                perm = torch.randperm(args.batch_size, device=device)
                # The metric's diagnostics take the losses' arguments.
                repr_args = (data, encoder, transition_model, projection, actor, args.gamma, perm)
                repr_losses = representation_losses(*repr_args, target_nets)
                repr_terms = {
                    "deeps_loss": args.deeps_coef * repr_losses["deeps_loss"],
                    "transition_loss": args.transition_coef * repr_losses["transition_loss"],
                }
                repr_loss = sum(repr_terms.values())
                if log_now:
                    grad_norms.update(encoder_grad_norms(repr_terms, encoder))
                    metric = metric_diagnostics(*repr_args, target_nets)
                encoder_optimizer.zero_grad()
                model_optimizer.zero_grad()
                repr_loss.backward()
                encoder_optimizer.step()
                model_optimizer.step()

                if num_updates % args.policy_frequency == 0:
                    actor_loss, alpha_loss = actor_and_alpha_losses(
                        data["obs"], encoder, actor, qf1, qf2, alpha, log_alpha, target_entropy
                    )
                    actor_optimizer.zero_grad()
                    actor_loss.backward()
                    actor_optimizer.step()
                    if args.autotune:
                        a_optimizer.zero_grad()
                        alpha_loss.backward()
                        a_optimizer.step()
                        alpha = log_alpha.detach().exp()

                if num_updates % args.target_network_frequency == 0:
                    soft_update(encoder, encoder_target, args.tau)
                    soft_update(qf1, qf1_target, args.tau)
                    soft_update(qf2, qf2_target, args.tau)
                    if polyak:
                        soft_update(transition_model, target_nets[0], args.deeps_target_tau)
                        soft_update(projection, target_nets[1], args.deeps_target_tau)

                if log_now:
                    losses = {
                        "qf1_loss": qf1_loss,
                        "qf2_loss": qf2_loss,
                        "qf_loss": qf_loss / 2.0,
                        "actor_loss": actor_loss,
                    }
                    if args.autotune:
                        losses["alpha_loss"] = alpha_loss
                    losses.update(repr_losses)
                    diverged = divergence(losses, global_step)
                    if diverged:  # the run ends, scored at its last evaluation (SPEC 1)
                        break
                    logged = check_finite(losses, global_step)
                    for name, value in logged.items():
                        writer.add_scalar(f"losses/{name}", value, global_step)
                    for prefix, group in (("grad_norms", grad_norms), ("metric", metric)):
                        for name, value in group.items():
                            diagnostics[f"{prefix}/{name}"].append((global_step, value.item()))
                            writer.add_scalar(f"{prefix}/{name}", value.item(), global_step)
                    writer.add_scalar("losses/qf1_values", qf1_a_values.mean().item(), global_step)
                    writer.add_scalar("losses/alpha", alpha.item(), global_step)
                    writer.add_scalar(
                        "charts/latent_norm", h.detach().norm(dim=1).mean().item(), global_step
                    )
                    writer.add_scalar(
                        "charts/SPS", global_step / (time.time() - start_time), global_step
                    )
            if diverged:
                break

        if global_step % args.eval_frequency == 0 or global_step == args.total_timesteps:
            eval_start = time.time()
            eval_seed = envs.eval_seed(args.seed, eval_count, args.eval_episodes)
            eval_returns = evaluate(encoder, actor, eval_envs, eval_seed, device)
            if args.capture_video:
                evaluate(encoder, actor, video_envs, eval_seed, device)
            eval_count += 1
            eval_time += time.time() - eval_start
            last_eval = float(eval_returns.mean())
            eval_history.append([global_step, last_eval])
            writer.add_scalar("eval/episodic_return", last_eval, global_step)
            writer.add_scalar("eval/episodic_return_std", float(eval_returns.std()), global_step)
            progress.write(
                f"step {global_step}: eval return {last_eval:.1f} ({eval_returns.std():.1f})"
            )
        progress.update(1)
        if global_step % 500 == 0:
            progress.set_postfix(
                SPS=int(global_step / (time.time() - start_time)), eval=f"{last_eval:.1f}"
            )
        if stop.signal:
            break

    progress.close()
    if diverged and not eval_history:  # nothing to score it at
        raise FloatingPointError(f"{diverged}, before the first evaluation; stopping the run")
    if diverged:
        print(f"DIVERGED: {diverged}; scored at its last evaluation", file=sys.stderr)
    wall_time = time.time() - start_time
    if args.save_model and not diverged:  # a diverged run's weights are NaN
        nets = {"encoder": encoder, "qf1": qf1, "qf2": qf2, "actor": actor}
        nets.update(transition_model=transition_model, projection=projection)
        checkpoint = {"args": asdict(args), **{k: m.state_dict() for k, m in nets.items()}}
        torch.save(checkpoint, os.path.join(run_path, "model.pt"))
    summary = {
        "args": asdict(args),
        "code_version": version,
        "diverged": diverged,
        "interrupted": stop.signal is not None,  # Ctrl-C or SIGTERM: scored at its last evaluation
        "metrics": {
            "final_eval_return": last_eval,
            "final_eval_return_std": float(eval_returns.std()),
            "best_eval_return": max((v for _, v in eval_history), default=float("nan")),
            "num_updates": num_updates,
            **{f"final_{k}": v for k, v in logged.items()},
        },
        "diagnostics": second_half_medians(diagnostics, global_step),
        "eval_curve": eval_history,
        "wall_time": wall_time,
        "sps": global_step / wall_time,
        "eval_time": eval_time,
        "train_sps": global_step / (wall_time - eval_time),
    }
    write_summary(run_path, summary)
    env.close()
    eval_envs.close()
    if args.capture_video:
        video_envs.close()
    writer.close()
    if stop.signal:
        print(
            f"{stop.signal}: stopped at step {global_step}, last eval {last_eval:.1f}; {run_path}"
        )
        sys.exit(128 + signal.Signals[stop.signal].value)
    print(f"final eval return {last_eval:.1f}; {summary['sps']:.0f} steps/s; {run_path}")
