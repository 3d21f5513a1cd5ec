"""Unit tests of the DBC pieces of dbc_sac.py (SPEC section 4): the bisimulation loss against
hand-computed numbers, the latent ball, the intrinsic reward, the representation losses and
their gradients, and evaluation returns that contain only the env's reward."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import (
    EVAL_EPISODES,
    NOISE,
    OBS_DIM,
    SMOKE,
    encoder_and_model,
    grads_are_none,
    grads_are_nonzero,
    make_batch,
    manual_eval_returns,
)

import dbc_sac
import deeps_sac
import envs


@pytest.fixture
def nets():
    return (*encoder_and_model(dbc_sac), dbc_sac.RewardDecoder(50, 64))


# ---------------------------------------------------------------------------------------------
# Bisimulation loss
# ---------------------------------------------------------------------------------------------


def huber(x: torch.Tensor) -> torch.Tensor:
    """The Huber penalty with threshold 1, written from its definition."""
    return torch.where(x.abs() < 1, 0.5 * x**2, x.abs() - 0.5)


def test_bisimulation_loss_hand_value():
    """Batch 3, 2 latent dims, pairs (0, 1), (1, 2), (2, 0); H(x) = x^2/2 if |x| < 1 else |x| - 1/2.

    pair (0,1): H(h diff) = H(-0.5), H(-3) = 0.125, 2.5;  H(r diff) = H(2) = 1.5;
                H(T diff) = H(0.2), H(-2) = 0.02, 1.5;  target = 1.5 + 0.5 * (0.02, 1.5) = 1.51, 2.25
                squared errors: (0.125 - 1.51)^2 = 1.918225, (2.5 - 2.25)^2 = 0.0625
    pair (1,2): H(1.5), H(2) = 1.0, 1.5;  H(-0.5) = 0.125;  H(-0.4), H(2.5) = 0.08, 2.0
                target = 0.165, 1.125;  squared errors 0.697225, 0.140625
    pair (2,0): H(-1), H(1) = 0.5, 0.5;  H(-1.5) = 1.0;  H(0.2), H(-0.5) = 0.02, 0.125
                target = 1.01, 1.0625;  squared errors 0.2601, 0.31640625
    loss = (1.918225 + 0.0625 + 0.697225 + 0.140625 + 0.2601 + 0.31640625) / 6 = 0.565846875
    """
    h = torch.tensor([[0.0, 0.0], [0.5, 3.0], [-1.0, 1.0]])
    rewards = torch.tensor([[2.0], [0.0], [0.5]])
    pred_next_h = torch.tensor([[0.2, 0.0], [0.0, 2.0], [0.4, -0.5]])
    perm = torch.tensor([1, 2, 0])
    target = dbc_sac.bisimulation_target(rewards, pred_next_h, 0.5, perm)
    torch.testing.assert_close(target, torch.tensor([[1.51, 2.25], [0.165, 1.125], [1.01, 1.0625]]))
    loss = dbc_sac.bisimulation_loss(h, target, perm)
    assert loss.shape == ()
    assert loss.item() == pytest.approx(0.565846875, rel=1e-6)


def test_bisimulation_loss_gradients():
    """The target carries no gradient; both members of a pair get one; self-pairs get none."""
    torch.manual_seed(1)
    h = torch.randn(4, 2, requires_grad=True)
    rewards = torch.randn(4, 1, requires_grad=True)
    pred_next_h = torch.randn(4, 2, requires_grad=True)
    perm = torch.tensor([1, 0, 2, 3])  # rows 0 and 1 form a pair, rows 2 and 3 meet themselves
    target = dbc_sac.bisimulation_target(rewards, pred_next_h, 0.99, perm)
    loss = dbc_sac.bisimulation_loss(h, target, perm)
    assert loss.shape == ()
    loss.backward()
    assert pred_next_h.grad is None and rewards.grad is None
    row_grad = h.grad.abs().sum(dim=1)
    assert row_grad[0] > 0 and row_grad[1] > 0
    assert row_grad[2] == 0 and row_grad[3] == 0


# ---------------------------------------------------------------------------------------------
# Latent ball (--latent-constraint normalize); the same helper in both scripts
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("module", [dbc_sac, deeps_sac])
def test_ball_normalize(module):
    x = torch.tensor([[3.0, 4.0], [29.9, 40.0], [0.0, 0.0], [-60.0, 80.0], [300.0, 400.0]])
    y = module.ball_normalize(x, 50.0)
    assert torch.equal(y[:3], x[:3])  # inside the ball (and the zero vector): unchanged exactly
    torch.testing.assert_close(y[3:], torch.tensor([[-30.0, 40.0], [30.0, 40.0]]))

    torch.manual_seed(0)
    h = torch.randn(64, 50) * torch.logspace(-2, 3, 64).unsqueeze(1)
    out = module.ball_normalize(h, 50.0)
    inside = h.norm(dim=1) < 50.0
    assert inside.any() and (~inside).any()
    assert torch.equal(out[inside], h[inside])
    torch.testing.assert_close(out[~inside].norm(dim=1), torch.full(((~inside).sum(),), 50.0))
    cosine = torch.nn.functional.cosine_similarity(out[~inside], h[~inside], dim=1)
    torch.testing.assert_close(cosine, torch.ones_like(cosine))


def test_encoder_and_model_obey_the_ball():
    radius = 0.5 / (1 - 0.99)
    encoder, transition_model = encoder_and_model(dbc_sac, max_norm=radius)
    h = encoder(torch.randn(32, OBS_DIM) * 1e4)
    assert h.norm(dim=1).max() <= radius * (1 + 1e-5)
    assert h.norm(dim=1).min() >= radius * (1 - 1e-5)
    with torch.no_grad():
        transition_model.net[-1].weight.mul_(1e4)
    next_h = transition_model(h, torch.rand(32, 1))
    assert next_h.norm(dim=1).max() <= radius * (1 + 1e-5)


def test_gamma_one_with_normalize_is_rejected():
    """The ball radius is 0.5 / (1 - gamma); check_args accepts --gamma 1.0 (range [0, 1]), and
    then `--gamma 1 --latent-constraint normalize` dies with ZeroDivisionError instead of a
    message naming the flag."""
    errors = dbc_sac.check_args(dbc_sac.Args(gamma=1.0, latent_constraint="normalize"))
    assert any(e.startswith("--gamma") for e in errors), errors


# ---------------------------------------------------------------------------------------------
# Intrinsic reward (the same function in both scripts)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("module", [dbc_sac, deeps_sac])
def test_intrinsic_reward_range_and_clip(module):
    encoder, transition_model = encoder_and_model(module)
    data = make_batch(32)
    bonus = module.intrinsic_reward(
        encoder, transition_model, data["obs"], data["actions"], data["next_obs"]
    )
    assert bonus.shape == (32,)
    assert bonus.min() >= 0.0 and bonus.max() <= 0.2
    huge = module.intrinsic_reward(
        encoder, transition_model, data["obs"] * 1e4, data["actions"], -data["next_obs"] * 1e4
    )
    torch.testing.assert_close(huge, torch.full((32,), 0.2), rtol=0, atol=1e-7)


@pytest.mark.parametrize("module", [dbc_sac, deeps_sac])
def test_intrinsic_reward_small_errors_are_not_clipped(module):
    encoder, transition_model = encoder_and_model(module)
    with torch.no_grad():
        transition_model.net[-1].weight.mul_(0.01)
        transition_model.net[-1].bias.zero_()
    data = make_batch(16)
    obs, next_obs, actions = 0.05 * data["obs"], 0.05 * data["next_obs"], data["actions"]
    bonus = module.intrinsic_reward(encoder, transition_model, obs, actions, next_obs)
    with torch.no_grad():
        error = (transition_model(encoder(obs), actions) - encoder(next_obs)).pow(2).mean(dim=1)
    expected = 2.0 * 0.5 * error
    assert expected.max() < 0.2 and expected.min() > 0  # below the clip
    torch.testing.assert_close(bonus, expected)
    assert not bonus.requires_grad


# ---------------------------------------------------------------------------------------------
# Representation losses
# ---------------------------------------------------------------------------------------------


def test_representation_losses_and_metric_diagnostics(nets):
    encoder, transition_model, reward_decoder = nets
    data, perm = make_batch(8), torch.randperm(8)
    losses = dbc_sac.representation_losses(data, *nets, 0.99, perm)
    metric = dbc_sac.metric_diagnostics(data, *nets, 0.99, perm)
    assert set(losses) == {"bisim_loss", "transition_loss", "reward_loss"}
    assert all(v.shape == () for v in losses.values())
    with torch.no_grad():
        h_ref = encoder(data["obs"])
        pred = transition_model(h_ref, data["actions"])
        transition_ref = 0.5 * (pred - encoder(data["next_obs"])).pow(2).mean()
        reward_ref = (reward_decoder(pred) - data["rewards"]).pow(2).mean()
        r = data["rewards"]
        target_ref = huber(r - r[perm]) + 0.99 * huber(pred - pred[perm])
        bisim_ref = (huber(h_ref - h_ref[perm]) - target_ref).pow(2).mean()
    torch.testing.assert_close(losses["transition_loss"].detach(), transition_ref)
    torch.testing.assert_close(losses["reward_loss"].detach(), reward_ref)
    torch.testing.assert_close(losses["bisim_loss"].detach(), bisim_ref)
    # The diagnostics, each from its definition, with no gradient.
    assert set(metric) == {"learned_distance", "target", "reward_distance", "embedding_std"}
    assert not any(v.requires_grad for v in metric.values())
    torch.testing.assert_close(metric["learned_distance"], huber(h_ref - h_ref[perm]).mean())
    torch.testing.assert_close(metric["target"], target_ref.mean())
    torch.testing.assert_close(metric["reward_distance"], (r - r[perm]).abs().mean())
    std_ref = ((h_ref - h_ref.mean(0)).pow(2).sum(0) / 7).sqrt().mean()
    torch.testing.assert_close(metric["embedding_std"], std_ref)


def test_bisimulation_loss_trains_only_the_encoder(nets):
    encoder, transition_model, reward_decoder = nets
    losses = dbc_sac.representation_losses(
        make_batch(8), encoder, transition_model, reward_decoder, 0.99, torch.randperm(8)
    )
    losses["bisim_loss"].backward()
    assert grads_are_nonzero(encoder)
    assert grads_are_none(transition_model) and grads_are_none(reward_decoder)


def test_transition_loss_stops_the_gradient_of_the_next_latent(nets):
    """The model loss's target stopgrad(phi(s')) sends nothing into the encoder: the encoder's
    gradient is the one through T's input phi(s) alone."""
    encoder, transition_model, reward_decoder = nets
    data = make_batch(8)
    losses = dbc_sac.representation_losses(
        data, encoder, transition_model, reward_decoder, 0.99, torch.randperm(8)
    )
    losses["transition_loss"].backward()
    assert grads_are_none(reward_decoder) and grads_are_nonzero(transition_model)
    got = [p.grad.clone() for p in encoder.parameters()]
    encoder.zero_grad()
    target = encoder(data["next_obs"]).detach()
    (
        0.5 * (transition_model(encoder(data["obs"]), data["actions"]) - target).pow(2).mean()
    ).backward()
    for g, p in zip(got, encoder.parameters()):
        torch.testing.assert_close(g, p.grad)


# ---------------------------------------------------------------------------------------------
# Evaluation sees the env's reward only
# ---------------------------------------------------------------------------------------------


def test_evaluate_returns_env_rewards(nets):
    """evaluate() on a vector env equals a manual rollout of each eval env; the eval env pays 1
    per step, so each return is the episode's length."""
    encoder, _, _ = nets
    actor = dbc_sac.Actor(50, 1, 32)
    args = dbc_sac.Args(noise=NOISE, eval_episodes=3)
    eval_envs = gym.vector.SyncVectorEnv([lambda: dbc_sac.make_env(args, evaluation=True)] * 3)
    returns = dbc_sac.evaluate(encoder, actor, eval_envs, 123, "cpu")
    eval_envs.close()
    assert returns.shape == (3,)
    np.testing.assert_allclose(returns, manual_eval_returns(dbc_sac, encoder, actor, args, 123, 3))
    assert np.all(returns >= 1) and np.all(returns == np.round(returns))


def test_logged_eval_return_is_the_env_return_with_intrinsic_reward(tiny_runs):
    """In a run with --intrinsic-reward, the final logged eval return is reproduced by evaluating
    the saved networks on the eval env (same seeds: envs.eval_seed of the evaluations so far)."""
    run = tiny_runs("dbc-none-ir", *SMOKE)
    checkpoint = torch.load(run.path / "model.pt", map_location="cpu", weights_only=True)
    encoder, actor = dbc_sac.Encoder(OBS_DIM, 50), dbc_sac.Actor(50, 1, 32)
    encoder.load_state_dict(checkpoint["encoder"])
    actor.load_state_dict(checkpoint["actor"])
    args = dbc_sac.Args(noise=NOISE, eval_episodes=EVAL_EPISODES)
    seed = envs.eval_seed(args.seed, len(run.summary["eval_curve"]) - 1, EVAL_EPISODES)
    returns = manual_eval_returns(dbc_sac, encoder, actor, args, seed, EVAL_EPISODES)
    assert run.summary["metrics"]["final_eval_return"] == pytest.approx(returns.mean())
    assert run.summary["metrics"]["final_eval_return_std"] == pytest.approx(returns.std())
    bonus = [v for _, v in run.scalars["charts/intrinsic_reward"]]
    assert bonus and all(0.0 <= v <= 0.2 + 1e-7 for v in bonus) and max(bonus) > 0
    assert math.isfinite(run.summary["metrics"]["final_bisim_loss"])
