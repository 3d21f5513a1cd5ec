"""Soft Actor-Critic on the noisy sparse cart-pole: the baseline of the DeePS paper.

Paper: "Deep Policy Similarities" (DeePS), section "Noisy sparse cartpole environment"
(Table 2, SAC row) and "Noisy cartpole with randomized rewards" (Table 3, SAC row).
Architecture after Kemertas & Aumentado-Armstrong 2021: an MLP encoder phi shared by the two
Q-heads and trained by the critic loss; the actor reads phi(s) with its gradient stopped.
Spec: SPEC.md sections 1, 2.1 and 3.

Run:
    python sac_continuous_cartpole.py --noise 0.1 --seed 3
    python sac_continuous_cartpole.py --sparsity 1.0 --randomize-rewards \
        --hidden-dim 128 --batch-size 1024 --lr-decay 0.99        # experiment 2
    tensorboard --logdir runs
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import asdict, dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim
import tyro

import envs


@dataclass
class Args(envs.RunArgs):  # the common flags (seed, run folder, ...) come first
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (prefix of the run folder)"""

    # Environment (SPEC 2.1)
    noise: float = 0.0
    """sigma of the N(0, sigma^2) noise in each extra observation dimension"""
    noise_dims: int = 8
    """number of extra noise dimensions appended to the 4 state values"""
    sparsity: float = 0.01
    """relative size rho of the rewarded region, in (0, 1]; 1 is the dense cart-pole reward"""
    randomize_rewards: bool = False
    """each rewarded step pays u ~ U(0.5, 1.5) (experiment 2)"""

    # Algorithm (SPEC 3)
    total_timesteps: int = 50_000
    """total environment steps"""
    learning_starts: int = 1_000
    """random-action steps before learning; then as many updates at once, then 1 per step"""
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
    lr_decay: float = 1.0
    """every learning rate is multiplied by this every 1,000 environment steps (experiment 2: 0.99)"""
    eval_frequency: int = 2_000
    """evaluate every this many environment steps (and at the end)"""
    eval_episodes: int = 10
    """episodes per evaluation, run as one batched vector env with action tanh(mean)"""
    log_frequency: int = 100
    """losses are logged (and checked for NaN) every this many updates"""


def check_args(args: Args) -> list[str]:
    """Every invalid value in ``args``, as messages that name the flag and its allowed range:
    the rules below, and > 0 for every other numeric flag."""
    rules = {
        "sparsity": (lambda v: 0.0 < v <= 1.0, "lie in (0, 1]"),
        "noise": (lambda v: 0.0 <= v < math.inf, "be a finite number >= 0"),
        "noise_dims": envs.NON_NEGATIVE,
        "learning_starts": envs.NON_NEGATIVE,
        "gamma": (lambda v: 0.0 <= v < 1.0, "lie in [0, 1)"),
        "tau": envs.UNIT_INTERVAL,
    }
    return envs.invalid_flags(args, rules)


def make_env(args: Args, evaluation: bool = False) -> gym.Env:
    """Training env (sparse, possibly randomized) or evaluation env (dense, same noise)."""
    if evaluation:
        env = envs.make_eval_cartpole(noise=args.noise, noise_dims=args.noise_dims)
    else:
        env = envs.make_cartpole(args.sparsity, args.noise, args.noise_dims, args.randomize_rewards)
    return gym.wrappers.RecordEpisodeStatistics(env)


def layer_init(layer: nn.Linear) -> nn.Linear:
    """Orthogonal weights, zero bias (SPEC 3)."""
    nn.init.orthogonal_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class Encoder(nn.Module):
    """phi: obs -> 50 -> 50 -> 50 -> 50, LeakyReLU between, no activation at the end."""

    def __init__(self, obs_dim: int, feature_dim: int = 50):
        super().__init__()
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
        return self.net(obs)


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
    """Squashed Gaussian policy on phi(s): hidden-hidden ReLU -> mean, log sigma in [-10, 2]."""

    def __init__(self, feature_dim: int, action_dim: int, hidden_dim: int = 256):
        super().__init__()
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
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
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


if __name__ == "__main__":
    args = tyro.cli(Args)
    if errors := check_args(args):
        sys.exit("error: " + "; ".join(errors))
    # The run folder and writer; python, numpy and torch seeded (SPEC 1); threads; device.
    run_name, run_path, writer, device = envs.start_run(args, envs.CARTPOLE_ID)
    code_version = envs.code_version()  # the commit that runs, kept in summary.json

    env = make_env(args)
    eval_envs = gym.vector.SyncVectorEnv(
        [lambda: make_env(args, evaluation=True)] * args.eval_episodes
    )
    env.action_space.seed(args.seed)
    obs_dim, action_dim = env.observation_space.shape[0], env.action_space.shape[0]

    encoder = Encoder(obs_dim, args.feature_dim).to(device)
    qf1 = QNetwork(args.feature_dim, action_dim, args.hidden_dim).to(device)
    qf2 = QNetwork(args.feature_dim, action_dim, args.hidden_dim).to(device)
    actor = Actor(args.feature_dim, action_dim, args.hidden_dim).to(device)
    encoder_target = Encoder(obs_dim, args.feature_dim).to(device)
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
    optimizers = [q_optimizer, actor_optimizer, a_optimizer]

    rb = ReplayBuffer(args.buffer_size, obs_dim, action_dim, device, args.seed)
    start_time, eval_time = time.time(), 0.0
    num_updates, eval_count, last_eval, eval_history = 0, 0, float("nan"), []
    logged: dict[str, float] = {}
    diverged = None  # why the run ended early: a loss became NaN or infinite
    actor_loss = alpha_loss = torch.zeros((), device=device)  # logged before the first actor update
    progress = envs.progress_bar(args, args.total_timesteps, run_name)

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
        stored_reward = reward

        # Time-limit ends are not terminal: the critic bootstraps through them (SPEC 3).
        rb.add(obs, next_obs, action, stored_reward, termination)
        obs = next_obs
        if termination or truncation:
            writer.add_scalar("charts/episodic_return", info["episode"]["r"], global_step)
            writer.add_scalar("charts/episodic_length", info["episode"]["l"], global_step)
            obs, _ = env.reset()

        if global_step % 1000 == 0 and args.lr_decay != 1.0:
            for optimizer in optimizers:
                for group in optimizer.param_groups:
                    group["lr"] *= args.lr_decay

        # ALGO LOGIC: training (a burst of `learning_starts` updates, then 1 per step)
        if global_step >= args.learning_starts:
            burst = args.learning_starts if global_step == args.learning_starts else 1
            for update in range(burst):
                if burst > 1 and update % 50 == 0:  # the bar's step count stands still here
                    progress.set_postfix_str(f"initial updates {update}/{burst}")
                num_updates += 1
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
                q_optimizer.zero_grad()
                qf_loss.backward()
                q_optimizer.step()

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

                if num_updates % args.log_frequency == 0:
                    losses = {
                        "qf1_loss": qf1_loss,
                        "qf2_loss": qf2_loss,
                        "qf_loss": qf_loss / 2.0,
                        "actor_loss": actor_loss,
                    }
                    if args.autotune:
                        losses["alpha_loss"] = alpha_loss
                    diverged = envs.divergence(losses, global_step)
                    if diverged:  # the run ends, scored at its last evaluation (SPEC 1)
                        break
                    logged = envs.check_finite(losses, global_step)
                    for name, value in logged.items():
                        writer.add_scalar(f"losses/{name}", value, global_step)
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

    progress.close()
    if diverged and not eval_history:  # nothing to score it at
        raise FloatingPointError(f"{diverged}, before the first evaluation; stopping the run")
    if diverged:
        print(f"DIVERGED: {diverged}; scored at its last evaluation", file=sys.stderr)
    wall_time = time.time() - start_time
    if args.save_model and not diverged:  # a diverged run's weights are NaN
        nets = {"encoder": encoder, "qf1": qf1, "qf2": qf2, "actor": actor}
        torch.save({k: m.state_dict() for k, m in nets.items()}, os.path.join(run_path, "model.pt"))
    summary = {
        "args": asdict(args),
        "code_version": code_version,
        "diverged": diverged,
        "metrics": {
            "final_eval_return": last_eval,
            "final_eval_return_std": float(eval_returns.std()),
            "best_eval_return": max(v for _, v in eval_history),
            "num_updates": num_updates,
            **{f"final_{k}": v for k, v in logged.items()},
        },
        "eval_curve": eval_history,
        "wall_time": wall_time,
        "sps": global_step / wall_time,
        "eval_time": eval_time,
        "train_sps": global_step / (wall_time - eval_time),
    }
    envs.write_summary(run_path, summary)
    env.close()
    eval_envs.close()
    writer.close()
    print(f"final eval return {last_eval:.1f}; {summary['sps']:.0f} steps/s; {run_path}")
