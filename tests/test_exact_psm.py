"""DeePS's loss against the exact policy similarity metric (PSM, Agarwal et al. 2021) on small
tabular MDPs (SPEC 5 and 9): deterministic transitions, a fixed policy, the PSM computed here by
fixed-point iteration with the project's (1 - gamma, gamma) weights and policy distance.

(a) The scripts' own target function, iterated with exact next states (the next states' current
    distances looked up in a table instead of measured between embeddings), converges to it.
(b) Gradient descent on the scripts' own loss, with a free embedding per state and the target
    recomputed from that embedding at every step (as the scripts do with psi), reaches it.

The crossing form's coupling of the two policies' actions is independent (MICo's), so its
operator gives a state a positive distance to itself whenever its policy can reach two
different next states. A learned distance d(z, z) is 0, so what the loss can reach is the fixed
point with zero self-distances; (b) checks that one, and that it bounds the W1 PSM from above.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from scipy.optimize import linprog

import deeps_ppo_crossing
import deeps_sac

GAMMA = 0.9
NUM_STATES = 4  # every metric on at most 4 points embeds in L1, so an embedding can realize it
ITERATIONS = 400  # GAMMA ** 400 < 1e-18


def all_pairs(n: int, with_self: bool):
    """A batch that holds each ordered pair (x, y) as rows (r, perm(r)): states and perm."""
    pairs = [(x, y) for x in range(n) for y in range(n) if with_self or x != y]
    xs, ys = torch.tensor(pairs).T
    m = len(pairs)
    return xs, ys, torch.cat([xs, ys]), torch.cat([torch.arange(m, 2 * m), torch.arange(m)])


def lookup_distance(table: torch.Tensor):
    """latent_distance on state indices: the table's entry, for the scripts' own target code."""
    return lambda u, v: table[u[..., 0], v[..., 0]]


def fit_free_embedding(
    target_of, states, perm, loss_fn, dims=16, steps=3000, seed=0, soft_update=None, tau=1.0
):
    """Adam on the loss of a free (state x dims) embedding; the target is recomputed at every
    step from the detached embedding, or with `soft_update` and tau < 1 from a Polyak copy of it
    moved by the script's own rule after each step (--deeps-target-tau). Returns the learned
    distance table mean_k |z_x - z_y|."""
    torch.manual_seed(seed)
    embedding = torch.nn.ParameterDict(
        {"z": torch.nn.Parameter(0.1 * torch.randn(NUM_STATES, dims))}
    )
    target_embedding = copy.deepcopy(embedding)
    z = embedding["z"]
    optimizer = torch.optim.Adam([z], lr=0.01)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1 - step / steps)
    for _ in range(steps):
        target_z = z.detach() if tau == 1.0 else target_embedding["z"].detach()
        loss = loss_fn(z[states], target_of(target_z), perm)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        if tau < 1.0:
            soft_update(embedding, target_embedding, tau)
    with torch.no_grad():
        return (z[:, None] - z[None]).abs().mean(-1)


# The scripts' target forms: online (tau 1), and Polyak copies at a rate that lags the embedding
# by about 20 of the 3,000 steps.
TAUS = pytest.mark.parametrize("tau", [1.0, 0.05], ids=["online", "polyak"])


# ---------------------------------------------------------------------------------------------
# SAC form: D = mean_k |tanh mu_x - tanh mu_y|, deterministic policy, next state s' = f(s)
# ---------------------------------------------------------------------------------------------

# tanh(mu) per state (two action dimensions) and the state the policy's action leads to.
SAC_ACTIONS = torch.tensor([[0.9, -0.2], [0.1, 0.5], [-0.7, 0.3], [0.4, -0.9]])
SAC_NEXT = torch.tensor([1, 2, 3, 0])


def sac_psm() -> torch.Tensor:
    """d(x, y) = (1 - gamma) D(x, y) + gamma d(x', y'), iterated to its fixed point."""
    policy_dist = (SAC_ACTIONS[:, None] - SAC_ACTIONS[None]).abs().mean(-1)
    d = torch.zeros(NUM_STATES, NUM_STATES)
    for _ in range(ITERATIONS):
        d = (1 - GAMMA) * policy_dist + GAMMA * d[SAC_NEXT][:, SAC_NEXT]
    return d


def sac_policy_distance(states, perm) -> torch.Tensor:
    """The script's policy distance on the batch, from the means mu = atanh(tanh mu)."""
    mean = torch.atanh(SAC_ACTIONS)[states]
    return deeps_sac.policy_distance(mean, mean[perm])


def test_sac_psm_is_a_bounded_nontrivial_metric():
    d = sac_psm()
    assert torch.all(d.diagonal() == 0) and torch.allclose(d, d.T)
    off = d[~torch.eye(NUM_STATES, dtype=torch.bool)]
    assert off.min() > 0.5 and off.max() <= 2.0  # within max D = 2 (SPEC 5)
    for x, y, w in np.ndindex(NUM_STATES, NUM_STATES, NUM_STATES):
        assert d[x, y] <= d[x, w] + d[w, y] + 1e-6


def test_sac_target_iterated_with_exact_next_states_converges_to_the_psm(monkeypatch):
    xs, ys, states, perm = all_pairs(NUM_STATES, with_self=True)
    policy_dist = sac_policy_distance(states, perm)
    table = torch.zeros(NUM_STATES, NUM_STATES)
    for _ in range(ITERATIONS):
        monkeypatch.setattr(deeps_sac, "latent_distance", lookup_distance(table))
        target = deeps_sac.deeps_target(SAC_NEXT[states][:, None], policy_dist, GAMMA, perm)
        table = torch.zeros_like(table).index_put((xs, ys), target[: len(xs)])
    torch.testing.assert_close(table, sac_psm(), atol=1e-6, rtol=0)


@TAUS
def test_sac_loss_with_a_free_embedding_reaches_the_psm(tau):
    _, _, states, perm = all_pairs(NUM_STATES, with_self=False)
    policy_dist = sac_policy_distance(states, perm)
    learned = fit_free_embedding(
        lambda z: deeps_sac.deeps_target(z[SAC_NEXT[states]], policy_dist, GAMMA, perm),
        states,
        perm,
        deeps_sac.deeps_loss,
        soft_update=deeps_sac.soft_update,
        tau=tau,
    )
    torch.testing.assert_close(learned, sac_psm(), atol=1e-4, rtol=0)


# ---------------------------------------------------------------------------------------------
# Crossing form: D = total variation, W with independent coupling, next state s' = f(s, a)
# ---------------------------------------------------------------------------------------------

NUM_ACTIONS = 3
CROSSING_PROBS = torch.tensor(
    [[0.7, 0.2, 0.1], [0.1, 0.1, 0.8], [0.3, 0.4, 0.3], [0.05, 0.9, 0.05]]
)
CROSSING_NEXT = torch.tensor([[1, 2, 0], [3, 3, 2], [0, 1, 3], [2, 0, 1]])  # next[s, a]


def crossing_fixed_point(zero_self_distance: bool) -> torch.Tensor:
    """d(x, y) = (1 - gamma) TV(x, y) + gamma sum_ab pi(a|x) pi(b|y) d(x'_a, y'_b), iterated."""
    p = CROSSING_PROBS
    tv = 0.5 * (p[:, None] - p[None]).abs().sum(-1)
    d = torch.zeros(NUM_STATES, NUM_STATES)
    for _ in range(ITERATIONS):
        next_d = d[CROSSING_NEXT[:, :, None, None], CROSSING_NEXT[None, None]]  # (x, a, y, b)
        d = (1 - GAMMA) * tv + GAMMA * torch.einsum("xa,yb,xayb->xy", p, p, next_d)
        if zero_self_distance:
            d.fill_diagonal_(0.0)
    return d


def wasserstein_psm(iterations: int = 80) -> np.ndarray:
    """The PSM itself: W1 over the next states' distances, by linear programming per pair."""
    p, nxt = CROSSING_PROBS.double().numpy(), CROSSING_NEXT.numpy()
    tv = 0.5 * np.abs(p[:, None] - p[None]).sum(-1)
    k = NUM_ACTIONS
    marginals = np.vstack([np.kron(np.eye(k), np.ones(k)), np.kron(np.ones(k), np.eye(k))])
    d = np.zeros((NUM_STATES, NUM_STATES))
    for _ in range(iterations):
        new = np.zeros_like(d)
        for x, y in zip(*np.triu_indices(NUM_STATES, 1)):
            cost = d[nxt[x]][:, nxt[y]].ravel()
            w1 = linprog(cost, A_eq=marginals, b_eq=np.concatenate([p[x], p[y]]), method="highs")
            new[x, y] = new[y, x] = (1 - GAMMA) * tv[x, y] + GAMMA * w1.fun
        d = new
    return d


def crossing_next_index(states) -> torch.Tensor:
    """The next state of each row for every action, shaped like next_z (B, A, 1)."""
    return CROSSING_NEXT[states][:, :, None]


def test_crossing_target_iterated_with_exact_next_states_converges_to_its_fixed_point(
    monkeypatch,
):
    xs, ys, states, perm = all_pairs(NUM_STATES, with_self=True)
    probs = CROSSING_PROBS[states]
    table = torch.zeros(NUM_STATES, NUM_STATES)
    for _ in range(ITERATIONS):
        monkeypatch.setattr(deeps_ppo_crossing, "latent_distance", lookup_distance(table))
        target = deeps_ppo_crossing.deeps_target(probs, crossing_next_index(states), GAMMA, perm)
        table = torch.zeros_like(table).index_put((xs, ys), target[: len(xs)])
    exact = crossing_fixed_point(zero_self_distance=False)
    torch.testing.assert_close(table, exact, atol=1e-6, rtol=0)
    # The independent coupling makes self-distances positive: this operator's fixed point is not
    # a metric, and each self-distance is a large fraction of the distances between states.
    assert exact.diagonal().min() > 0.1
    assert exact.diagonal().min() > 0.5 * exact[~torch.eye(NUM_STATES, dtype=torch.bool)].min()


@TAUS
def test_crossing_loss_with_a_free_embedding_reaches_the_zero_self_distance_fixed_point(tau):
    _, _, states, perm = all_pairs(NUM_STATES, with_self=False)
    probs = CROSSING_PROBS[states]
    learned = fit_free_embedding(
        lambda z: deeps_ppo_crossing.deeps_target(probs, z[CROSSING_NEXT[states]], GAMMA, perm),
        states,
        perm,
        deeps_ppo_crossing.deeps_loss,
        soft_update=deeps_ppo_crossing.soft_update,
        tau=tau,
    )
    reachable = crossing_fixed_point(zero_self_distance=True)
    torch.testing.assert_close(learned, reachable, atol=1e-4, rtol=0)
    # Bounded by max TV = 1 (SPEC 9), and an upper bound on the W1 PSM, strictly above it here.
    off = ~torch.eye(NUM_STATES, dtype=torch.bool)
    psm = torch.as_tensor(wasserstein_psm(), dtype=torch.float32)
    assert reachable.max() <= 1.0
    assert torch.all(reachable[off] >= psm[off] - 1e-5)
    assert torch.all(reachable[off] > 1.2 * psm[off])


@pytest.mark.parametrize("module", [deeps_sac, deeps_ppo_crossing])
def test_the_policy_distance_weight(module):
    """The policy distance enters the target with weight 1 - gamma: with identical next
    embeddings (no transition term) the target is exactly (1 - gamma) D."""
    xs, ys, states, perm = all_pairs(NUM_STATES, with_self=True)
    ones = torch.ones(len(states))
    if module is deeps_sac:
        target = module.deeps_target(torch.zeros(len(states), 4), ones, GAMMA, perm)
    else:
        probs = CROSSING_PROBS[states]
        target = module.deeps_target(probs, torch.zeros(len(states), NUM_ACTIONS, 4), GAMMA, perm)
        ones = 0.5 * (probs - probs[perm]).abs().sum(-1)
    torch.testing.assert_close(target, (1 - GAMMA) * ones)
