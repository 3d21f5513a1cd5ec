"""Unit tests of the DeePS pieces of deeps_sac.py (SPEC section 5): the policy distance, the
metric-space distance, the DeePS loss against hand-computed numbers, the projection, and the
representation losses (policy actions, not buffer actions; gradients only where they belong)."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from conftest import encoder_and_model, grads_are_none, grads_are_nonzero, make_batch

import deeps_sac


@pytest.fixture
def nets():
    encoder, transition_model = encoder_and_model(deeps_sac)
    return encoder, transition_model, deeps_sac.Projection(50, 32), deeps_sac.Actor(50, 1, 32)


# ---------------------------------------------------------------------------------------------
# Distances
# ---------------------------------------------------------------------------------------------


def test_policy_distance_hand_values():
    atanh = torch.atanh
    one_dim = deeps_sac.policy_distance(
        atanh(torch.tensor([[0.5]])), atanh(torch.tensor([[-0.25]]))
    )
    assert one_dim.shape == (1,)
    assert one_dim.item() == pytest.approx(0.75)  # |0.5 - (-0.25)|
    mean_i = atanh(torch.tensor([[0.5, 0.1], [0.5, -0.8]]))
    mean_j = atanh(torch.tensor([[-0.25, 0.1], [-0.25, 0.2]]))
    # (0.75 + 0) / 2 = 0.375 and (0.75 + 1.0) / 2 = 0.875: the mean over action dims
    torch.testing.assert_close(
        deeps_sac.policy_distance(mean_i, mean_j), torch.tensor([0.375, 0.875])
    )


def test_policy_distance_properties():
    torch.manual_seed(0)
    a, b = torch.randn(64, 3) * 3, torch.randn(64, 3) * 3
    assert torch.equal(deeps_sac.policy_distance(a, a), torch.zeros(64))
    assert torch.equal(deeps_sac.policy_distance(a, b), deeps_sac.policy_distance(b, a))
    extreme = deeps_sac.policy_distance(torch.full((1, 3), 50.0), torch.full((1, 3), -50.0))
    assert extreme.item() == pytest.approx(2.0)


def test_latent_distance_hand_value_and_bound_in_the_ball():
    u, v = torch.tensor([[1.0, -2.0, 0.5]]), torch.tensor([[0.0, 1.0, 0.5]])
    assert deeps_sac.latent_distance(u, v).item() == pytest.approx((1 + 3 + 0) / 3)
    # normalize ablation: in the L2 ball of radius sqrt(50) the mean |difference| is at most 2.
    torch.manual_seed(0)
    radius = math.sqrt(50)
    x = deeps_sac.ball_normalize(torch.randn(256, 50) * 100, radius)
    y = deeps_sac.ball_normalize(-x + 1e-3 * torch.randn(256, 50), radius)
    d = deeps_sac.latent_distance(x, y)
    assert d.max() <= 2.0 + 1e-5 and d.max() > 1.0


# ---------------------------------------------------------------------------------------------
# DeePS loss
# ---------------------------------------------------------------------------------------------


def test_deeps_loss_hand_value_and_gradients():
    """Batch 3, 2 dims, pairs (0, 1), (1, 2), (2, 0), gamma 0.9, d = mean |u_k - v_k|.

    d(z_i, z_j):   (1 + 0.5)/2 = 0.75,  (1.5 + 0)/2 = 0.75,  (0.5 + 0.5)/2 = 0.5
    d(z'_i, z'_j): (0 + 0.4)/2 = 0.2,   (0.8 + 1.2)/2 = 1.0, (0.8 + 0.8)/2 = 0.8
    D_ij = 0.5, 1.0, 0.0 -> target = 0.1 D + 0.9 d' = 0.23, 1.0, 0.72
    loss = (0.52^2 + 0.25^2 + 0.22^2) / 3 = (0.2704 + 0.0625 + 0.0484) / 3 = 0.1271
    """
    z = torch.tensor([[0.0, 0.0], [1.0, 0.5], [-0.5, 0.5]], requires_grad=True)
    policy_next_z = torch.tensor([[0.2, 0.2], [0.2, -0.2], [1.0, 1.0]], requires_grad=True)
    policy_dist = torch.tensor([0.5, 1.0, 0.0], requires_grad=True)
    perm = torch.tensor([1, 2, 0])
    target = deeps_sac.deeps_target(policy_next_z, policy_dist, 0.9, perm)
    torch.testing.assert_close(target, torch.tensor([0.23, 1.0, 0.72]))
    loss = deeps_sac.deeps_loss(z, target, perm)
    assert loss.shape == ()
    assert loss.item() == pytest.approx(0.1271, rel=1e-5)
    loss.backward()
    assert policy_next_z.grad is None and policy_dist.grad is None
    assert (z.grad.abs().sum(dim=1) > 0).all()


# ---------------------------------------------------------------------------------------------
# Projection
# ---------------------------------------------------------------------------------------------


def test_projection_is_bounded_and_does_not_saturate():
    torch.manual_seed(0)
    projection = deeps_sac.Projection(50, 32)
    for scale in (1.0, 1e3, 1e6):
        z = projection(torch.randn(128, 50) * scale)
        assert z.shape == (128, 32)
        # The LayerNorm keeps tanh out of saturation whatever the encoder's scale (SPEC 5).
        assert (z.abs() > 0.99).float().mean() < 0.1, scale


# ---------------------------------------------------------------------------------------------
# Representation losses
# ---------------------------------------------------------------------------------------------


def deeps_value(data, nets, perm) -> torch.Tensor:
    return deeps_sac.representation_losses(data, *nets, 0.99, perm)["deeps_loss"].detach()


def _base_metric(data, nets, perm) -> torch.Tensor:
    metric = deeps_sac.metric_diagnostics(data, *nets, 0.99, perm)
    return torch.stack([metric["policy_distance"], metric["target"]])


def test_representation_losses_and_metric_diagnostics(nets):
    encoder, transition_model, projection, actor = nets
    data, perm = make_batch(8), torch.randperm(8)
    losses = deeps_sac.representation_losses(data, *nets, 0.99, perm)
    metric = deeps_sac.metric_diagnostics(data, *nets, 0.99, perm)
    assert set(losses) == {"deeps_loss", "transition_loss"}
    assert all(v.shape == () for v in losses.values())
    with torch.no_grad():
        h_ref = encoder(data["obs"])
        mean, _ = actor(h_ref)
        dist = (torch.tanh(mean) - torch.tanh(mean[perm])).abs().mean(1)
        next_z = projection(transition_model(h_ref, torch.tanh(mean)))  # the policy's action
        target_ref = 0.01 * dist + 0.99 * (next_z - next_z[perm]).abs().mean(1)
        z = projection(h_ref)
        learned_ref = (z - z[perm]).abs().mean(1)
        deeps_ref = (learned_ref - target_ref).pow(2).mean()
        pred = transition_model(h_ref, data["actions"])  # T itself learns the buffer's actions
        transition_ref = 0.5 * (pred - encoder(data["next_obs"])).pow(2).mean()
    torch.testing.assert_close(losses["deeps_loss"].detach(), deeps_ref)
    torch.testing.assert_close(losses["transition_loss"].detach(), transition_ref)
    # The diagnostics, each from its definition, with no gradient.
    assert set(metric) == {
        "learned_distance",
        "target",
        "policy_distance",
        "embedding_std",
        "predicted_next_distance",
        "observed_next_distance",
    }
    assert not any(v.requires_grad for v in metric.values())
    torch.testing.assert_close(metric["learned_distance"], learned_ref.mean())
    torch.testing.assert_close(metric["target"], target_ref.mean())
    torch.testing.assert_close(metric["policy_distance"], dist.mean())
    std_ref = ((z - z.mean(0)).pow(2).sum(0) / 7).sqrt().mean()
    torch.testing.assert_close(metric["embedding_std"], std_ref)
    # T's next states (the buffer's actions) and the observed ones, both through psi.
    with torch.no_grad():
        pred_z, observed_z = projection(pred), projection(encoder(data["next_obs"]))
    torch.testing.assert_close(
        metric["predicted_next_distance"], (pred_z - pred_z[perm]).abs().mean(1).mean()
    )
    torch.testing.assert_close(
        metric["observed_next_distance"], (observed_z - observed_z[perm]).abs().mean(1).mean()
    )


def test_deeps_loss_uses_the_policy_not_the_buffer_actions(nets):
    data, perm = make_batch(8), torch.randperm(8)
    other_actions = {**data, "actions": -data["actions"]}
    base = deeps_sac.representation_losses(data, *nets, 0.99, perm)
    changed = deeps_sac.representation_losses(other_actions, *nets, 0.99, perm)
    assert torch.equal(base["deeps_loss"], changed["deeps_loss"])
    assert torch.equal(_base_metric(data, nets, perm), _base_metric(other_actions, nets, perm))
    assert not torch.equal(base["transition_loss"], changed["transition_loss"])

    encoder, transition_model, projection, actor = nets
    other_actor = copy.deepcopy(actor)
    with torch.no_grad():
        other_actor.fc_mean.weight.add_(0.5 * torch.randn_like(other_actor.fc_mean.weight))
    other_nets = (encoder, transition_model, projection, other_actor)
    assert not torch.equal(deeps_value(data, nets, perm), deeps_value(data, other_nets, perm))


def test_representation_gradients(nets):
    """The DeePS loss trains the encoder and psi only; the model loss trains T (and phi through
    T's input), never psi or the actor."""
    encoder, transition_model, projection, actor = nets
    losses = deeps_sac.representation_losses(make_batch(8), *nets, 0.99, torch.randperm(8))
    losses["deeps_loss"].backward(retain_graph=True)
    assert grads_are_nonzero(encoder) and grads_are_nonzero(projection)
    assert grads_are_none(actor) and grads_are_none(transition_model)
    projection.zero_grad(set_to_none=True)
    losses["transition_loss"].backward()
    assert grads_are_nonzero(transition_model)
    assert grads_are_none(actor) and grads_are_none(projection)


@pytest.mark.parametrize("max_norm", [None, math.sqrt(50)], ids=["none", "normalize"])
def test_representation_losses_without_projection(nets, max_norm):
    """--latent-constraint none / normalize: the same loss on h itself (psi = identity)."""
    actor = nets[3]
    encoder, model = encoder_and_model(deeps_sac, seed=1, max_norm=max_norm)
    data, perm = make_batch(8), torch.randperm(8)
    data["obs"] = 10 * data["obs"]  # far enough out for the ball to bind under normalize
    identity_nets = (encoder, model, torch.nn.Identity(), actor)
    losses = deeps_sac.representation_losses(data, *identity_nets, 0.99, perm)
    with torch.no_grad():
        h = encoder(data["obs"])
        mean, _ = actor(h)
        next_h = model(h, torch.tanh(mean))
        dist = deeps_sac.policy_distance(mean, mean[perm])
        target = 0.01 * dist + 0.99 * (next_h - next_h[perm]).abs().mean(1)
        expected = ((h - h[perm]).abs().mean(1) - target).pow(2).mean()
    torch.testing.assert_close(losses["deeps_loss"].detach(), expected)
    if max_norm is not None:
        assert h.norm(dim=1).max() <= max_norm * (1 + 1e-5)


def test_target_nets_compute_the_next_states(nets):
    """--deeps-target-tau < 1: the target's next states come from the copies of T and psi,
    while the learned distance and the forward-model loss stay on the online networks."""
    encoder, transition_model, projection, actor = nets
    target_model, target_projection = copy.deepcopy(transition_model), copy.deepcopy(projection)
    with torch.no_grad():
        for p in (*target_model.parameters(), *target_projection.parameters()):
            p.add_(0.3 * torch.randn_like(p))
    data, perm = make_batch(8), torch.randperm(8)
    copies = (target_model, target_projection)
    losses = deeps_sac.representation_losses(data, *nets, 0.99, perm, copies)
    metric = deeps_sac.metric_diagnostics(data, *nets, 0.99, perm, copies)
    online = deeps_sac.representation_losses(data, *nets, 0.99, perm)
    with torch.no_grad():
        h = encoder(data["obs"])
        mean, _ = actor(h)
        dist = (torch.tanh(mean) - torch.tanh(mean[perm])).abs().mean(1)
        next_z = target_projection(target_model(h, torch.tanh(mean)))
        target_ref = 0.01 * dist + 0.99 * (next_z - next_z[perm]).abs().mean(1)
        z = projection(h)
        deeps_ref = ((z - z[perm]).abs().mean(1) - target_ref).pow(2).mean()
    torch.testing.assert_close(losses["deeps_loss"].detach(), deeps_ref)
    torch.testing.assert_close(metric["target"], target_ref.mean())
    assert not torch.equal(losses["deeps_loss"], online["deeps_loss"])
    torch.testing.assert_close(losses["transition_loss"], online["transition_loss"])
    # The copies get no gradient; psi's comes from the learned distance alone.
    (losses["deeps_loss"] + losses["transition_loss"]).backward()
    assert grads_are_none(target_model) and grads_are_none(target_projection)
    assert grads_are_nonzero(projection)
