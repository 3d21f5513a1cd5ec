"""Mutation testing of the training scripts' update rules.

Each mutant is one textual change of one rule in one script (a sign, a mask, a detach, a
coefficient, a schedule, min for max, ...). For every mutant the script is changed in a copy
of the repository in a temporary folder and the script's fast rule tests run there; a mutant
is *killed* when a test fails. A mutant that no test can kill because it computes the same
numbers is listed with the reason (``equivalent``). A mutant whose text is no longer found
(the script changed) is an error, so the list cannot go stale silently.

    python tools/mutation.py                      # all mutants
    python tools/mutation.py --script ppo_crossing.py --list
    python tools/mutation.py -k clip              # mutants whose name contains "clip"

Exit status 0 when every mutant is killed or marked equivalent. See docs/testing.md.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

REPO_ROOT = Path(__file__).resolve().parents[1]
SAC_FAMILY = ("sac_continuous_cartpole.py", "dbc_sac.py", "deeps_sac.py")
PPO_FAMILY = ("ppo_crossing.py", "rapid_ppo.py", "dbc_ppo_crossing.py", "deeps_ppo_crossing.py")

# The tests each script's mutants run: its cases of the rule tests (ids name the script) and
# the unit tests of its method.
TESTS = {
    "sac_continuous_cartpole.py": ["tests/test_sac_rules.py", "-k", "sac_continuous_cartpole"],
    **{
        script: [
            "tests/test_sac_rules.py",
            "tests/test_dbc_sac.py",  # with -k, the cases of this script
            "tests/test_deeps_sac.py",
            "tests/test_sac_scripts.py::test_replay_buffer_transitions",
            "tests/test_sac_scripts.py::test_tensorboard_scalars",
            "-k",
            name.split("_")[0],
        ]
        for script, name in (("dbc_sac.py", "dbc_sac"), ("deeps_sac.py", "deeps_sac"))
    },
    **{
        script: [
            "tests/test_ppo_rules.py",
            "tests/test_crossing_units.py",
            "tests/test_crossing_scripts.py::test_rewards_bootstrap_only_true_truncations",
            "tests/test_crossing_scripts.py::test_stored_next_observations_are_final_at_ends",
            "tests/test_crossing_scripts.py::test_ranking_buffer_rows_are_the_episodes_steps",
            "-k",
            keyword,
        ]
        for script, keyword in (
            ("ppo_crossing.py", "ppo_crossing and not dbc and not deeps"),
            ("rapid_ppo.py", "rapid_ppo"),
            # the module-level unit tests of the method have no script in their ids
            ("dbc_ppo_crossing.py", "dbc or bisimulation or reward_decoder"),
            (
                "deeps_ppo_crossing.py",
                "deeps or policy_distance or latent_distance or next_distance or projection"
                " or next_latents",
            ),
        )
    },
}


@dataclass(frozen=True)
class Mutant:
    script: str
    name: str
    old: str
    new: str
    equivalent: Optional[str] = None  # why no test can kill it


# (name, text, its mutated form[, why it is equivalent]) in every script of the family.
SAC_RULES = [
    # SAC (SPEC 3): critic target
    ("target-twin-max", "torch.min(qf1_next_target", "torch.max(qf1_next_target"),
    ("target-entropy-term-sign", ") - alpha * next_log_pi", ") + alpha * next_log_pi"),
    ("target-no-entropy", ") - alpha * next_log_pi", ") - 0 * next_log_pi"),
    ("target-no-mask", '(1 - data["dones"]) * gamma', "gamma"),
    ("target-mask-inverted", '(1 - data["dones"])', 'data["dones"]'),
    ("target-no-gamma", ") * gamma * min_qf", ") * min_qf"),
    (
        "target-heads-read-online-encoder",
        'next_h_target = encoder_target(data["next_obs"])',
        'next_h_target = encoder(data["next_obs"])',
    ),
    (
        "next-action-from-target-encoder",
        'actor.get_action(encoder(data["next_obs"]))',
        'actor.get_action(encoder_target(data["next_obs"]))',
    ),
    (
        "target-reads-online-head",
        "qf1_target(next_h_target, next_actions)",
        "qf1(next_h_target, next_actions)",
    ),
    (
        "target-with-gradient",
        "    with torch.no_grad():\n        # Next action",
        "    if True:\n        # Next action",
    ),
    # SAC: critic loss
    (
        "critic-one-head-twice",
        'qf2_a_values = qf2(h, data["actions"])',
        'qf2_a_values = qf1(h, data["actions"])',
    ),
    ("critic-l1", "F.mse_loss(qf1_a_values", "F.l1_loss(qf1_a_values"),
    ("critic-one-head-trained", "qf_loss = qf1_loss + qf2_loss", "qf_loss = qf1_loss"),
    # SAC: tanh-squashed Gaussian
    (
        "tanh-correction-sign",
        "normal.log_prob(x_t) - torch.log(",
        "normal.log_prob(x_t) + torch.log(",
    ),
    (
        "tanh-correction-dropped",
        "normal.log_prob(x_t) - torch.log(",
        "normal.log_prob(x_t) - 0 * torch.log(",
    ),
    ("log-prob-mean-over-dims", "log_prob.sum(1, keepdim=True)", "log_prob.mean(1, keepdim=True)"),
    (
        "log-std-range",
        "LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0",
        "LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0",
    ),
    ("log-std-map", "* (log_std + 1)", "* (log_std - 1)"),
    # SAC: actor and temperature
    ("actor-loss-sign", "(alpha * log_pi - min_qf_pi)", "(alpha * log_pi + min_qf_pi)"),
    ("actor-twin-max", "torch.min(qf1(h_actor, pi)", "torch.max(qf1(h_actor, pi)"),
    ("actor-no-entropy", "(alpha * log_pi - min_qf_pi)", "(0 * log_pi - min_qf_pi)"),
    (
        "actor-input-with-gradient",
        "    with torch.no_grad():\n        h_actor = encoder(obs)",
        "    if True:\n        h_actor = encoder(obs)",
    ),
    (
        "actor-alpha-with-gradient",
        "(alpha * log_pi - min_qf_pi)",
        "(log_alpha.exp() * log_pi - min_qf_pi)",
    ),
    ("alpha-loss-sign", "(-log_alpha.exp() * (", "(log_alpha.exp() * ("),
    (
        "alpha-loss-entropy-sign",
        "log_pi.detach() + target_entropy",
        "log_pi.detach() - target_entropy",
    ),
    ("alpha-loss-no-detach", "log_pi.detach() + target_entropy", "log_pi + target_entropy"),
    ("alpha-loss-on-log-alpha", "(-log_alpha.exp() * (", "(-log_alpha * ("),
    (
        "target-entropy-sign",
        "target_entropy = -float(action_dim)",
        "target_entropy = float(action_dim)",
    ),
    (
        "alpha-not-refreshed",
        "a_optimizer.step()\n                        alpha = log_alpha.detach().exp()",
        "a_optimizer.step()",
    ),
    # SAC: targets, schedules, optimizers
    (
        "polyak-one-minus-tau",
        "torch._foreach_lerp_(targets, list(net.parameters()), tau)",
        "torch._foreach_lerp_(targets, list(net.parameters()), 1 - tau)",
    ),
    (
        "polyak-moves-online",
        "torch._foreach_lerp_(targets, list(net.parameters()), tau)",
        "torch._foreach_lerp_(list(net.parameters()), targets, tau)",
    ),
    (
        "polyak-skips-encoder",
        "soft_update(encoder, encoder_target, args.tau)",
        "pass",
    ),
    (
        "target-frequency",
        "num_updates % args.target_network_frequency == 0",
        "num_updates % args.policy_frequency == 0",
    ),
    (
        "policy-frequency",
        "num_updates % args.policy_frequency == 0",
        "num_updates % args.policy_frequency != 0",
    ),
    (
        "burst-of-one",
        "args.learning_starts if global_step == args.learning_starts else 1",
        "1",
    ),
    (
        "critic-optimizer-without-encoder",
        "[*encoder.parameters(), *qf1.parameters(), *qf2.parameters()], lr=args.q_lr",
        "[*qf1.parameters(), *qf2.parameters()], lr=args.q_lr",
    ),
    ("actor-lr", "actor.parameters(), lr=args.policy_lr", "actor.parameters(), lr=args.q_lr"),
    ("lr-decay-set", 'group["lr"] *= args.lr_decay', 'group["lr"] = args.lr_decay'),
    ("lr-decay-period", "global_step % 1000 == 0 and", "global_step % 500 == 0 and"),
    (
        "lr-decay-skips-alpha",
        "optimizers = [q_optimizer, actor_optimizer, a_optimizer",
        "optimizers = [q_optimizer, actor_optimizer",
    ),
    (
        "time-limit-is-terminal",
        "stored_reward, termination)",
        "stored_reward, termination or truncation)",
    ),
]

PPO_RULES = [
    # PPO (SPEC 6): clipped surrogate
    (
        "surrogate-sign",
        "pg_loss = torch.max(pg_loss1, pg_loss2).mean()",
        "pg_loss = -torch.max(pg_loss1, pg_loss2).mean()",
    ),
    ("surrogate-unclipped-sign", "pg_loss1 = -advantages * ratio", "pg_loss1 = advantages * ratio"),
    ("surrogate-min", "torch.max(pg_loss1, pg_loss2)", "torch.min(pg_loss1, pg_loss2)"),
    (
        "surrogate-no-clip",
        "-advantages * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)",
        "-advantages * ratio",
    ),
    (
        "surrogate-clip-range",
        "torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)",
        "torch.clamp(ratio, 1 - args.clip_coef, 1 + 2 * args.clip_coef)",
    ),
    ("ratio-inverted", "logratio = newlogprob - logprobs", "logratio = logprobs - newlogprob"),
    ("approx-kl", "((ratio - 1) - logratio).mean()", "(ratio - 1).mean()"),
    ("clipfrac", "(ratio - 1.0).abs() > args.clip_coef", "(ratio - 1.0).abs() < args.clip_coef"),
    # advantage normalization
    (
        "norm-adv-off",
        "    if args.norm_adv:\n        advantages =",
        "    if False:\n        advantages =",
    ),
    ("norm-adv-no-centering", "(advantages - advantages.mean()) /", "advantages /"),
    ("norm-adv-no-scaling", "(advantages.std() + 1e-8)", "1.0"),
    # value loss
    (
        "value-clip-min",
        "torch.max(v_loss_unclipped, v_loss_clipped)",
        "torch.min(v_loss_unclipped, v_loss_clipped)",
    ),
    ("value-clip-off", "    if args.clip_vloss:\n", "    if False:\n"),
    (
        "value-clip-around-new",
        "v_clipped = values + torch.clamp(",
        "v_clipped = newvalue.detach() + torch.clamp(",
    ),
    (
        "value-clip-range",
        "torch.clamp(newvalue - values, -args.clip_coef, args.clip_coef)",
        "torch.clamp(newvalue - values, -1.0, 1.0)",
    ),
    ("value-half-clipped", "v_loss = 0.5 * torch.max(", "v_loss = torch.max("),
    (
        "value-half-unclipped",
        "v_loss = 0.5 * ((newvalue - returns) ** 2).mean()",
        "v_loss = ((newvalue - returns) ** 2).mean()",
    ),
    # total loss
    (
        "entropy-bonus-sign",
        "pg_loss - args.ent_coef * entropy_loss",
        "pg_loss + args.ent_coef * entropy_loss",
    ),
    ("vf-coef", "v_loss * args.vf_coef", "v_loss"),
    # optimizer step
    ("no-grad-clip", "clip_grad_norm(params, args.max_grad_norm)", "pass"),
    (
        "grad-clip-norm",
        "clip_grad_norm(params, args.max_grad_norm)",
        "clip_grad_norm(params, 10 * args.max_grad_norm)",
    ),
    (
        "grad-clip-scales-up",
        "torch.clamp(max_norm / (norm + 1e-6), max=1.0)",
        "(max_norm / (norm + 1e-6))",
    ),
    # the rollout's numpy policy (SPEC 6: actions sampled from pi, as the torch forward does)
    (
        "rollout-sampling-reversed",
        "(cdf < uniform * cdf[:, -1:]).sum(axis=-1)",
        "(cdf > uniform * cdf[:, -1:]).sum(axis=-1)",
    ),
    ("rollout-value-from-policy-head", "w, b = self.layers[3]", "w, b = self.layers[2]"),
    ("adam-eps", "eps=1e-5", "eps=1e-8"),
    ("epochs", "for _epoch in range(args.update_epochs):", "for _epoch in range(1):"),
    ("no-shuffle", "np.random.shuffle(b_inds)", "pass"),
    # GAE and episode ends (SPEC 6: truncation bootstraps V(final obs), nothing crosses an end)
    ("gae-no-mask", "nonterminal = 1.0 - episode_ends[t]", "nonterminal = 1.0"),
    (
        "gae-trace-crosses-ends",
        "gamma * gae_lambda * nonterminal * last_gae",
        "gamma * gae_lambda * last_gae",
    ),
    ("gae-no-lambda", "gamma * gae_lambda * nonterminal", "gamma * nonterminal"),
    ("gae-next-value", "else values[t + 1]", "else values[t]"),
    (
        "returns-are-advantages",
        "return advantages, advantages + values",
        "return advantages, advantages",
    ),
    ("truncation-not-an-end", "ended = terminations | truncations", "ended = terminations"),
    (
        "goal-on-time-limit-bootstrapped",
        "bootstrap = truncations & ~terminations",
        "bootstrap = truncations",
    ),
    ("bootstrap-undiscounted", "+= args.gamma * final_values", "+= final_values"),
]

RAPID_RULES = [
    # RAPID (SPEC 7): imitation after each finished episode
    (
        "imitation-steps-per-rollout",
        "range(args.imitation_steps * finished_episodes)",
        "range(args.imitation_steps)",
    ),
    ("imitation-loss-sign", "return -logprob.mean()", "return logprob.mean()"),
    (
        "imitation-batch",
        "ranking_buffer.sample(args.imitation_batch_size)",
        "ranking_buffer.sample(2 * args.imitation_batch_size)",
    ),
    (
        "imitation-clipped",
        "il_loss.backward()\n            optimizer.step()",
        "il_loss.backward()\n            clip_grad_norm(params, args.max_grad_norm)\n            optimizer.step()",
    ),
]

# DBC and DeePS on SAC (SPEC 4 and 5): the representation step. The same sign/detach rules of
# the forward model in both; the target and its terms in each.
MODEL_RULES = [
    (
        "model-target-with-gradient",
        '    with torch.no_grad():\n        next_h = encoder(batch["next_obs"])',
        '    if True:\n        next_h = encoder(batch["next_obs"])',
    ),
    (
        "model-loss-half",
        '"transition_loss": 0.5 * (pred_next_h - next_h)',
        '"transition_loss": (pred_next_h - next_h)',
    ),
    (
        "model-loss-stops-encoder",
        'pred_next_h = transition_model(h, batch["actions"])',
        'pred_next_h = transition_model(h.detach(), batch["actions"])',
    ),
    (
        "transition-coef-dropped",
        'args.transition_coef * repr_losses["transition_loss"]',
        'repr_losses["transition_loss"]',
    ),
    ("encoder-not-stepped", "encoder_optimizer.step()", "pass"),
    (
        "ball-always-rescales",
        "x * torch.clamp(radius / norm.clamp_min(1e-12), max=1.0)",
        "x * (radius / norm.clamp_min(1e-12))",
    ),
    ("intrinsic-no-cap", "return coef * error.clamp(max=cap)", "return coef * error"),
    ("intrinsic-no-half", "error = 0.5 * (transition_model", "error = (transition_model"),
    (
        "intrinsic-not-stored",
        "stored_reward, episode_intrinsic = reward + bonus,",
        "stored_reward, episode_intrinsic = reward,",
    ),
]
# DBC's target and loss, the same functions in dbc_sac.py and dbc_ppo_crossing.py.
BISIM_RULES = [
    (
        "bisim-target-no-reward",
        "return reward_dist + gamma * transition_dist",
        "return gamma * transition_dist",
    ),
    (
        "bisim-target-no-gamma",
        "return reward_dist + gamma * transition_dist",
        "return reward_dist + transition_dist",
    ),
    (
        "bisim-target-l1-rewards",
        'F.smooth_l1_loss(rewards, rewards[perm], reduction="none")',
        "(rewards - rewards[perm]).abs()",
    ),
    (
        "bisim-target-unpaired",
        "F.smooth_l1_loss(pred_next_h, pred_next_h[perm]",
        "F.smooth_l1_loss(pred_next_h, pred_next_h.flip(0)",
    ),
    (
        "bisim-loss-abs",
        "(z_dist - target.detach()).pow(2).mean()",
        "(z_dist - target.detach()).abs().mean()",
    ),
    (
        "bisim-loss-l1-latents",
        'z_dist = F.smooth_l1_loss(h, h[perm], reduction="none")',
        "z_dist = (h - h[perm]).abs()",
    ),
    (
        "bisim-loss-target-detach",
        "(z_dist - target.detach())",
        "(z_dist - target)",
    ),
    (
        "bisim-target-with-gradient",
        "    with torch.no_grad():\n        target = bisimulation_target(",
        "    if True:\n        target = bisimulation_target(",
        "bisimulation_loss also detaches the target",
    ),
]
DBC_RULES = [
    ("reward-decoder-reads-h", "reward_decoder(pred_next_h)", "reward_decoder(h)"),
    (
        "bisim-coef-dropped",
        'args.bisim_coef * repr_losses["bisim_loss"]',
        'repr_losses["bisim_loss"]',
    ),
    (
        "reward-loss-dropped",
        '"reward_loss": repr_losses["reward_loss"],',
        '"reward_loss": 0 * repr_losses["reward_loss"],',
    ),
    (
        "decoder-without-reward-decoder",
        "[*transition_model.parameters(), *reward_decoder.parameters()],",
        "[*transition_model.parameters()],",
    ),
    ("ball-radius", "max_norm = 0.5 / (1 - args.gamma)", "max_norm = 1.0 / (1 - args.gamma)"),
]
DEEPS_RULES = [
    (
        "metric-target-dbc-weights",
        "return (1 - gamma) * policy_dist + gamma *",
        "return policy_dist + gamma *",
    ),
    (
        "metric-target-no-gamma",
        "policy_dist + gamma * latent_distance(policy_next_z",
        "policy_dist + latent_distance(policy_next_z",
    ),
    (
        "target-unpaired-next",
        "latent_distance(policy_next_z, policy_next_z[perm])",
        "latent_distance(policy_next_z, policy_next_z)",
    ),
    (
        "policy-distance-unpaired",
        "policy_distance(mean, mean[perm])",
        "policy_distance(mean, mean)",
    ),
    (
        "policy-distance-untanhed",
        "(torch.tanh(mean_i) - torch.tanh(mean_j)).abs()",
        "(mean_i - mean_j).abs()",
    ),
    (
        "next-state-buffer-action",
        "projection(transition_model(h, torch.tanh(mean)))",
        'projection(transition_model(h, batch["actions"]))',
    ),
    (
        "next-state-unsquashed-action",
        "projection(transition_model(h, torch.tanh(mean)))",
        "projection(transition_model(h, mean))",
    ),
    (
        "latent-distance-sum",
        "return (u - v).abs().mean(dim=-1)",
        "return (u - v).abs().sum(dim=-1)",
    ),
    ("deeps-loss-abs", "- target.detach()).pow(2).mean()", "- target.detach()).abs().mean()"),
    (
        "deeps-loss-target-detach",
        "- target.detach()).pow(2).mean()",
        "- target).pow(2).mean()",
    ),
    (
        "metric-stops-encoder",
        "deeps_loss(projection(h), target, perm)",
        "deeps_loss(projection(h.detach()), target, perm)",
    ),
    (
        "deeps-coef-dropped",
        'args.deeps_coef * repr_losses["deeps_loss"]',
        'repr_losses["deeps_loss"]',
    ),
    (
        "projection-not-trained",
        "[*encoder.parameters(), *projection.parameters()], lr=args.encoder_lr",
        "[*encoder.parameters()], lr=args.encoder_lr",
    ),
    ("projection-no-layernorm", "nn.LayerNorm(projection_dim),", "nn.Identity(),"),
    ("ball-radius", "max_norm = math.sqrt(args.feature_dim)", "max_norm = 0.5 / (1 - args.gamma)"),
]

# The crossing siblings' own representation terms (SPEC 8 and 9).
CROSSING_MODEL_RULES = [
    (
        "model-target-with-gradient",
        '    with torch.no_grad():\n        next_h = agent.encoder(batch["next_obs"])',
        '    if True:\n        next_h = agent.encoder(batch["next_obs"])',
    ),
    (
        "model-loss-half",
        '"transition_loss": 0.5 * (pred_next_h - next_h)',
        '"transition_loss": (pred_next_h - next_h)',
    ),
    (
        "model-loss-stops-encoder",
        'pred_next_h = transition_model(h, batch["actions"])',
        'pred_next_h = transition_model(h.detach(), batch["actions"])',
    ),
    (
        "transition-coef-dropped",
        'args.transition_coef * repr_losses["transition_loss"]',
        'repr_losses["transition_loss"]',
    ),
    (
        "next-obs-not-final",
        'real_next_obs[ended] = np.stack(infos["final_obs"][ended])',
        "real_next_obs[ended] = real_next_obs[ended]",
    ),
]
DBC_PPO_RULES = [
    ("reward-decoder-reads-h", "reward_decoder(pred_next_h)", "reward_decoder(h)"),
    (
        "bisim-coef-dropped",
        'args.bisim_coef * repr_losses["bisim_loss"]',
        'repr_losses["bisim_loss"]',
    ),
    (
        "reward-coef-dropped",
        'args.reward_coef * repr_losses["reward_loss"]',
        'repr_losses["reward_loss"]',
    ),
    (
        "bisim-reads-bootstrapped-rewards",
        '"rewards": b_env_rewards[mb_inds],',
        '"rewards": b_returns[mb_inds, None],',
    ),
    (
        "optimizer-without-reward-decoder",
        "params = [*agent.parameters(), *transition_model.parameters(), *reward_decoder.parameters()]",
        "params = [*agent.parameters(), *transition_model.parameters()]",
    ),
]
DEEPS_PPO_RULES = [
    (
        "metric-target-dbc-weights",
        "return (1 - gamma) * policy_dist + gamma * next_dist",
        "return policy_dist + gamma * next_dist",
    ),
    (
        "metric-target-no-gamma",
        "return (1 - gamma) * policy_dist + gamma * next_dist",
        "return (1 - gamma) * policy_dist + next_dist",
    ),
    (
        "tv-no-half",
        "return 0.5 * (probs_i - probs_j).abs().sum(dim=-1)",
        "return (probs_i - probs_j).abs().sum(dim=-1)",
    ),
    (
        "tv-unpaired",
        "policy_dist = policy_distance(probs, probs[perm])",
        "policy_dist = policy_distance(probs, probs)",
    ),
    (
        "w-unpaired",
        "expected_next_distance(probs, probs[perm], next_z, next_z[perm])",
        "expected_next_distance(probs, probs[perm], next_z, next_z)",
    ),
    (
        "w-one-policy",
        "expected_next_distance(probs, probs[perm], next_z, next_z[perm])",
        "expected_next_distance(probs, probs, next_z, next_z[perm])",
    ),
    ("w-pairing-transposed", '"ba,bc,bac->b"', '"ba,bc,bca->b"'),
    (
        "latent-distance-sum",
        "return (u - v).abs().mean(dim=-1)",
        "return (u - v).abs().sum(dim=-1)",
    ),
    ("deeps-loss-abs", "- target.detach()).pow(2).mean()", "- target.detach()).abs().mean()"),
    (
        "deeps-loss-target-detach",
        "- target.detach()).pow(2).mean()",
        "- target).pow(2).mean()",
    ),
    (
        "deeps-target-with-gradient",
        "        with torch.no_grad():\n            probs = torch.softmax(",
        "        if True:\n            probs = torch.softmax(",
        "deeps_loss also detaches the target",
    ),
    (
        "metric-stops-encoder",
        "deeps_loss(projection(h), target, perm)",
        "deeps_loss(projection(h.detach()), target, perm)",
    ),
    (
        "deeps-coef-dropped",
        'args.deeps_coef * repr_losses["deeps_loss"]',
        'repr_losses["deeps_loss"]',
    ),
    ("projection-no-layernorm", "nn.LayerNorm(projection_dim),", "nn.Identity(),"),
    (
        "optimizer-without-projection",
        "params = [*agent.parameters(), *transition_model.parameters(), *projection.parameters()]",
        "params = [*agent.parameters(), *transition_model.parameters()]",
    ),
    (
        "switch-late",
        "aggregating = global_step >= args.aggregation_start",
        "aggregating = global_step > args.aggregation_start",
    ),
    (
        "ranking-after-switch",
        "                if not aggregating:\n                    ranking_buffer.insert(",
        "                if True:\n                    ranking_buffer.insert(",
    ),
]

MUTANTS: list[Mutant] = [
    *(Mutant(script, *rule) for script in SAC_FAMILY for rule in SAC_RULES),
    *(Mutant(script, *rule) for script in SAC_FAMILY[1:] for rule in MODEL_RULES),
    *(
        Mutant(script, *rule)
        for script in ("dbc_sac.py", "dbc_ppo_crossing.py")
        for rule in BISIM_RULES
    ),
    *(Mutant("dbc_sac.py", *rule) for rule in DBC_RULES),
    *(Mutant("deeps_sac.py", *rule) for rule in DEEPS_RULES),
    *(Mutant(script, *rule) for script in PPO_FAMILY for rule in PPO_RULES),
    *(
        Mutant(script, *rule)
        for script in ("rapid_ppo.py", "deeps_ppo_crossing.py")
        for rule in RAPID_RULES
    ),
    *(Mutant(script, *rule) for script in PPO_FAMILY[2:] for rule in CROSSING_MODEL_RULES),
    *(Mutant("dbc_ppo_crossing.py", *rule) for rule in DBC_PPO_RULES),
    *(Mutant("deeps_ppo_crossing.py", *rule) for rule in DEEPS_PPO_RULES),
]


def copy_repository(dest: Path) -> None:
    """The scripts, envs.py, pyproject.toml and tests/ (no git, no runs)."""
    for path in REPO_ROOT.glob("*.py"):
        shutil.copy2(path, dest / path.name)
    shutil.copy2(REPO_ROOT / "pyproject.toml", dest / "pyproject.toml")
    shutil.copytree(
        REPO_ROOT / "tests", dest / "tests", ignore=shutil.ignore_patterns("__pycache__")
    )


def run_tests(workdir: Path, script: str, timeout: int) -> tuple[int, str]:
    """pytest's exit status on the script's tests in ``workdir`` (-1 on timeout) and the first
    failing test (or the last line of pytest's output)."""
    command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *TESTS[script]]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    try:
        result = subprocess.run(
            command, cwd=workdir, env=env, capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return -1, f"timeout after {timeout} s"
    lines = result.stdout.strip().splitlines() or [""]
    failed = [line for line in lines if line.startswith(("FAILED", "ERROR"))]
    return result.returncode, (failed or lines)[0 if failed else -1]


# pytest's exit statuses: 1 a test failed, 2 interrupted (an import or collection error of the
# mutant), -1 our timeout. Anything else (usage error, no test collected) is a broken setup.
KILLED_CODES = (1, 2, -1)


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--script", help="only the mutants of this script")
    parser.add_argument("-k", dest="keyword", help="only mutants whose name contains this")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--timeout", type=int, default=600, help="seconds per mutant")
    args = parser.parse_args(argv)
    mutants = [
        m
        for m in MUTANTS
        if (args.script is None or m.script == args.script)
        and (args.keyword is None or args.keyword in m.name)
    ]
    if args.list:
        for m in mutants:
            reason = f"  (equivalent: {m.equivalent})" if m.equivalent else ""
            print(f"{m.script:28} {m.name}{reason}")
        return 0
    sources = {m.script: (REPO_ROOT / m.script).read_text() for m in mutants}
    for m in mutants:
        if (count := sources[m.script].count(m.old)) != 1:
            print(f"error: {m.script} {m.name}: the text to mutate occurs {count} times")
            return 2
    verdicts: dict[str, list[Mutant]] = {"killed": [], "equivalent": [], "SURVIVED": []}
    wrongly_equivalent, start = [], time.time()
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        copy_repository(workdir)
        for script in sources:
            code, detail = run_tests(workdir, script, args.timeout)
            if code != 0:
                print(f"error: the tests of {script} do not pass unmutated ({code}): {detail}")
                return 2
        for i, m in enumerate(mutants, 1):
            (workdir / m.script).write_text(sources[m.script].replace(m.old, m.new))
            t0 = time.time()
            code, detail = run_tests(workdir, m.script, args.timeout)
            (workdir / m.script).write_text(sources[m.script])
            if code not in (0, *KILLED_CODES):
                print(f"error: {m.script} {m.name}: pytest exited with {code}: {detail}")
                return 2
            killed = code != 0
            verdict = "killed" if killed else "equivalent" if m.equivalent else "SURVIVED"
            verdicts[verdict].append(m)
            if killed and m.equivalent:
                wrongly_equivalent.append(m)
            elapsed = time.time() - t0
            print(f"[{i}/{len(mutants)}] {verdict:10} {m.script:28} {m.name} ({elapsed:.0f} s)")
            if killed:
                print(f"    {detail}")
    counts = ", ".join(f"{len(ms)} {verdict.lower()}" for verdict, ms in verdicts.items())
    print(f"\n{len(mutants)} mutants: {counts} ({time.time() - start:.0f} s)")
    for m in verdicts["SURVIVED"]:
        print(f"  survived: {m.script} {m.name}")
    for m in wrongly_equivalent:
        print(f"  marked equivalent but killed: {m.script} {m.name}")
    return 1 if verdicts["SURVIVED"] or wrongly_equivalent else 0


if __name__ == "__main__":
    sys.exit(main())
