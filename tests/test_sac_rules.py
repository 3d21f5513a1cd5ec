"""The SAC family's update rules (SPEC 3) against computations written here from the formulas:
the critic target and loss, the actor and temperature losses with the tanh correction, the
Polyak update, and, through the scripts' own loops, the order of the updates, their
frequencies, the parameters each optimizer moves, the learning-rate decay and the bootstrap
through time-limit ends. Each test fixes weights and a batch, runs the script's code once and
compares losses, gradients or parameters with a few lines of plain torch."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import DBC, DEEPS, SAC, run_in_process

import dbc_sac
import deeps_sac
import envs
import sac_continuous_cartpole

MODULES = {SAC: sac_continuous_cartpole, DBC: dbc_sac, DEEPS: deeps_sac}
OBS, FEATURES, HIDDEN, ACTIONS, BATCH = 6, 5, 16, 2, 8
ALPHA, GAMMA = 0.3, 0.9
# The networks critic_losses reads, in its order.
CRITIC_ARGS = ("encoder", "qf1", "qf2", "encoder_target", "qf1_target", "qf2_target", "actor")


def by_script(scripts=MODULES):
    return pytest.mark.parametrize("script", list(scripts))


def networks(module, seed: int = 0) -> dict[str, torch.nn.Module]:
    """Online networks and target copies with their own weights (so a mix-up shows)."""
    torch.manual_seed(seed)
    return {
        "encoder": module.Encoder(OBS, FEATURES),
        "qf1": module.QNetwork(FEATURES, ACTIONS, HIDDEN),
        "qf2": module.QNetwork(FEATURES, ACTIONS, HIDDEN),
        "actor": module.Actor(FEATURES, ACTIONS, HIDDEN),
        "encoder_target": module.Encoder(OBS, FEATURES),
        "qf1_target": module.QNetwork(FEATURES, ACTIONS, HIDDEN),
        "qf2_target": module.QNetwork(FEATURES, ACTIONS, HIDDEN),
    }


def batch(seed: int = 1) -> dict[str, torch.Tensor]:
    """Random transitions; every other one terminal."""
    g = torch.Generator().manual_seed(seed)
    return {
        "obs": torch.randn(BATCH, OBS, generator=g),
        "next_obs": torch.randn(BATCH, OBS, generator=g),
        "actions": torch.rand(BATCH, ACTIONS, generator=g) * 2 - 1,
        "rewards": torch.rand(BATCH, 1, generator=g),
        "dones": (torch.arange(BATCH) % 2).float()[:, None],
    }


def squashed_sample(actor, h, noise):
    """a = tanh(mean + std * noise) and log pi(a) with the tanh change of variables."""
    mean, log_std = actor(h)
    u = mean + log_std.exp() * noise
    a = torch.tanh(u)
    log_gauss = -0.5 * noise**2 - log_std - 0.5 * math.log(2 * math.pi)
    return a, (log_gauss - torch.log(1 - a**2 + 1e-6)).sum(1, keepdim=True)


def soft_target(nets, data, alpha: float, gamma: float, noise):
    """y = r + gamma (1 - d) (min_k Q_k'(phi'(s'), a') - alpha log pi(a'|s')), a' ~ pi(phi(s'))."""
    with torch.no_grad():
        next_a, next_log_pi = squashed_sample(
            nets["actor"], nets["encoder"](data["next_obs"]), noise
        )
        next_h = nets["encoder_target"](data["next_obs"])
        q_next = torch.min(nets["qf1_target"](next_h, next_a), nets["qf2_target"](next_h, next_a))
        return data["rewards"] + gamma * (1 - data["dones"]) * (q_next - alpha * next_log_pi)


def grads(loss, params):
    return torch.autograd.grad(loss, list(params), retain_graph=True, allow_unused=True)


def assert_same_grads(got, expected):
    for g, e in zip(got, expected, strict=True):
        torch.testing.assert_close(g, e)


def parameters(nets, *names):
    return [p for name in names for p in nets[name].parameters()]


@by_script()
def test_actor_log_std_is_mapped_into_its_range(script):
    actor = networks(MODULES[script])["actor"]
    with torch.no_grad():
        actor.fc_logstd.weight.mul_(50.0)  # reach both ends of the range
        h = torch.randn(64, FEATURES)
        mean, log_std = actor(h)
        x = actor.trunk(h)
        torch.testing.assert_close(mean, actor.fc_mean(x))
        torch.testing.assert_close(log_std, -10.0 + 6.0 * (torch.tanh(actor.fc_logstd(x)) + 1.0))
    assert log_std.min() < -9.0 and log_std.max() > 1.0


@by_script()
def test_get_action_is_a_squashed_gaussian_with_the_tanh_correction(script):
    actor = networks(MODULES[script])["actor"]
    h = torch.randn(BATCH, FEATURES)
    torch.manual_seed(3)
    action, log_pi, mean_action = actor.get_action(h)
    torch.manual_seed(3)
    expected_action, expected_log_pi = squashed_sample(actor, h, torch.randn(BATCH, ACTIONS))
    assert action.shape == (BATCH, ACTIONS) and log_pi.shape == (BATCH, 1)
    torch.testing.assert_close(action, expected_action)
    torch.testing.assert_close(log_pi, expected_log_pi)
    torch.testing.assert_close(mean_action, torch.tanh(actor(h)[0]))


@by_script()
def test_critic_target_losses_and_gradients(script):
    module, nets, data = MODULES[script], networks(MODULES[script]), batch()
    alpha = torch.tensor([ALPHA])
    torch.manual_seed(5)
    critic_args = (nets[k] for k in CRITIC_ARGS)
    qf1_loss, qf2_loss, qf1_values, h = module.critic_losses(data, *critic_args, alpha, GAMMA)
    torch.manual_seed(5)
    y = soft_target(nets, data, ALPHA, GAMMA, torch.randn(BATCH, ACTIONS))
    expected_h = nets["encoder"](data["obs"])
    q1, q2 = nets["qf1"](expected_h, data["actions"]), nets["qf2"](expected_h, data["actions"])
    expected = (((q1 - y) ** 2).mean(), ((q2 - y) ** 2).mean())
    assert qf1_loss.shape == qf2_loss.shape == () and qf1_values.shape == (BATCH, 1)
    torch.testing.assert_close(h, expected_h)
    torch.testing.assert_close(qf1_values, q1)
    torch.testing.assert_close((qf1_loss, qf2_loss), expected)
    # The gradient reaches the encoder and both heads, never the target side.
    online = parameters(nets, "encoder", "qf1", "qf2")
    assert_same_grads(grads(qf1_loss + qf2_loss, online), grads(sum(expected), online))
    target_side = parameters(nets, "actor", "encoder_target", "qf1_target", "qf2_target")
    assert all(g is None for g in grads(qf1_loss + qf2_loss, target_side))


@by_script()
def test_actor_and_alpha_losses_and_gradients(script):
    module, nets, data = MODULES[script], networks(MODULES[script]), batch()
    log_alpha = torch.tensor([math.log(ALPHA)], requires_grad=True)
    alpha, target_entropy = log_alpha.detach().exp(), -float(ACTIONS)
    torch.manual_seed(7)
    actor_args = (nets[k] for k in ("encoder", "actor", "qf1", "qf2"))
    actor_loss, alpha_loss = module.actor_and_alpha_losses(
        data["obs"], *actor_args, alpha, log_alpha, target_entropy
    )
    torch.manual_seed(7)
    h = nets["encoder"](data["obs"]).detach()
    a, log_pi = squashed_sample(nets["actor"], h, torch.randn(BATCH, ACTIONS))
    min_q = torch.min(nets["qf1"](h, a), nets["qf2"](h, a))
    expected_actor = (ALPHA * log_pi - min_q).mean()
    expected_alpha = -(log_alpha.exp() * (log_pi.detach() + target_entropy)).mean()
    assert actor_loss.shape == alpha_loss.shape == ()
    torch.testing.assert_close(actor_loss, expected_actor)
    torch.testing.assert_close(alpha_loss, expected_alpha)
    actor_params = list(nets["actor"].parameters())
    assert_same_grads(grads(actor_loss, actor_params), grads(expected_actor, actor_params))
    # The actor's loss reaches neither the encoder nor the temperature.
    assert all(g is None for g in grads(actor_loss, [*nets["encoder"].parameters(), log_alpha]))
    # The temperature's gradient: d/d log_alpha = -alpha * mean(log pi + target entropy).
    (alpha_grad,) = grads(alpha_loss, [log_alpha])
    torch.testing.assert_close(alpha_grad, -ALPHA * (log_pi.detach() + target_entropy).mean()[None])
    assert all(g is None for g in grads(alpha_loss, [*actor_params, *nets["encoder"].parameters()]))


@by_script()
def test_soft_update_is_polyak_averaging(script):
    nets = networks(MODULES[script])
    online, target = nets["qf1"], nets["qf1_target"]
    before = [p.detach().clone() for p in target.parameters()]
    online_before = [p.detach().clone() for p in online.parameters()]
    MODULES[script].soft_update(online, target, 0.25)
    for p, tp, old in zip(online.parameters(), target.parameters(), before):
        torch.testing.assert_close(tp, 0.25 * p + 0.75 * old)
    for p, old in zip(online.parameters(), online_before):
        assert torch.equal(p, old)


# ---------------------------------------------------------------------------------------------
# The scripts' loops: three updates replayed by hand from the same seed
# ---------------------------------------------------------------------------------------------

TINY = {"batch": 6, "features": 8, "hidden": 8, "steps": 3, "model": 8, "projection": 4}
LRS = {"q": 1e-2, "policy": 2e-2, "alpha": 3e-2, "encoder": 4e-2, "model": 5e-2}
REPR_COEF = 0.7  # --bisim-coef / --deeps-coef, not the default, so a dropped weight shows
TRANSITION_COEF = 0.6  # --transition-coef, likewise
LOOP_ARGS = [
    *("--total-timesteps", "3", "--learning-starts", "3", "--batch-size", "6"),
    *("--feature-dim", "8", "--hidden-dim", "8", "--eval-episodes", "1", "--log-frequency", "1"),
    *("--policy-frequency", "2", "--target-network-frequency", "3", "--tau", "0.3"),
    *("--init-alpha", "0.2", "--q-lr", "1e-2", "--policy-lr", "2e-2", "--alpha-lr", "3e-2"),
    *("--gamma", "0.8", "--noise", "0.5", "--no-progress-bar", "--run-name", "r"),
]
METHOD_ARGS = {
    SAC: [],
    DBC: ["--transition-hidden-dim", "8", "--bisim-coef", str(REPR_COEF)],
    DEEPS: [
        "--transition-hidden-dim",
        "8",
        "--projection-dim",
        "4",
        "--deeps-coef",
        str(REPR_COEF),
    ],
}
for extra in (METHOD_ARGS[DBC], METHOD_ARGS[DEEPS]):
    extra += ["--encoder-lr", "4e-2", "--model-lr", "5e-2"]
    extra += ["--transition-coef", str(TRANSITION_COEF)]


def huber(x: torch.Tensor) -> torch.Tensor:
    return torch.where(x.abs() < 1, 0.5 * x**2, x.abs() - 0.5)


def dbc_loss(nets, data, gamma: float, perm) -> torch.Tensor:
    """SPEC 4: 0.5 bisim + model + reward (here 0.7 bisim + 0.6 model + reward), the
    bisimulation target without gradient."""
    h = nets["encoder"](data["obs"])
    with torch.no_grad():
        next_h = nets["encoder"](data["next_obs"])
    pred = nets["transition_model"](h, data["actions"])
    r, fixed = data["rewards"], pred.detach()
    target = huber(r - r[perm]) + gamma * huber(fixed - fixed[perm])
    bisim = ((huber(h - h[perm]) - target) ** 2).mean()
    model = 0.5 * ((pred - next_h) ** 2).mean()
    reward = ((nets["reward_decoder"](pred) - r) ** 2).mean()
    return REPR_COEF * bisim + TRANSITION_COEF * model + reward


def deeps_loss(nets, data, gamma: float, perm) -> torch.Tensor:
    """SPEC 5: 0.5 DeePS + model (here 0.7 and 0.6); target (1 - gamma) D + gamma d(psi(h'_i), psi(h'_j)) with
    h' = T(h, tanh mu(h)), D the mean |tanh mu_i - tanh mu_j|, all without gradient."""
    h, psi, model = nets["encoder"](data["obs"]), nets["projection"], nets["transition_model"]
    with torch.no_grad():
        next_h = nets["encoder"](data["next_obs"])
        action = torch.tanh(nets["actor"](h)[0])
        policy_dist = (action - action[perm]).abs().mean(1)
        next_z = psi(model(h, action))
        target = (1 - gamma) * policy_dist + gamma * (next_z - next_z[perm]).abs().mean(1)
    z = psi(h)
    metric = (((z - z[perm]).abs().mean(1) - target) ** 2).mean()
    model_loss = 0.5 * ((model(h, data["actions"]) - next_h) ** 2).mean()
    return REPR_COEF * metric + TRANSITION_COEF * model_loss


# Per method: the networks built after the SAC ones (in the script's order), the parameters of
# the representation optimizers (encoder side, model side), and the loss.
METHODS = {
    DBC: (
        ("transition_model", "reward_decoder"),
        ("encoder",),
        ("transition_model", "reward_decoder"),
        dbc_loss,
    ),
    DEEPS: (
        ("transition_model", "projection"),
        ("encoder", "projection"),
        ("transition_model",),
        deeps_loss,
    ),
}


def method_networks(module, script: str, f: int, width: int) -> dict:
    built = {
        "transition_model": lambda: module.TransitionModel(f, 1, width),
        "reward_decoder": lambda: module.RewardDecoder(f, width),
        "projection": lambda: module.Projection(f, TINY["projection"]),
    }
    return {name: built[name]() for name in METHODS[script][0]} if script in METHODS else {}


def replay_updates(module, script: str, ns) -> dict:
    """SPEC 3's schedule from the seed: networks built in the script's order, then for update
    n = 1, 2, 3 on a batch drawn as the buffer draws it: a critic step (encoder and heads), the
    method's representation step (its own two optimizers, pairs from a random permutation), an
    actor and alpha step when n % 2 == 0, and a Polyak step of tau 0.3 when n % 3 == 0."""
    args, rb = ns["args"], ns["rb"]
    obs_dim, f, hid = rb.obs.shape[1], TINY["features"], TINY["hidden"]
    torch.manual_seed(args.seed)
    nets = {
        "encoder": module.Encoder(obs_dim, f),
        "qf1": module.QNetwork(f, 1, hid),
        "qf2": module.QNetwork(f, 1, hid),
        "actor": module.Actor(f, 1, hid),
    }
    nets["encoder_target"] = module.Encoder(obs_dim, f)  # built, then loaded: the draws count
    nets["qf1_target"], nets["qf2_target"] = module.QNetwork(f, 1, hid), module.QNetwork(f, 1, hid)
    for name in ("encoder", "qf1", "qf2"):
        nets[f"{name}_target"].load_state_dict(nets[name].state_dict())
    nets.update(method_networks(module, script, f, TINY["model"]))
    log_alpha = torch.tensor([math.log(0.2)], requires_grad=True)
    q_opt = torch.optim.Adam(parameters(nets, "encoder", "qf1", "qf2"), lr=LRS["q"])
    actor_opt = torch.optim.Adam(nets["actor"].parameters(), lr=LRS["policy"])
    alpha_opt = torch.optim.Adam([log_alpha], lr=LRS["alpha"])
    if script in METHODS:
        _, encoder_side, model_side, representation_loss = METHODS[script]
        repr_opts = (
            torch.optim.Adam(parameters(nets, *encoder_side), lr=LRS["encoder"]),
            torch.optim.Adam(parameters(nets, *model_side), lr=LRS["model"]),
        )
    rng = np.random.default_rng(args.seed)
    for n in range(1, TINY["steps"] + 1):
        idx = rng.integers(0, TINY["steps"], size=TINY["batch"])
        data = {
            "obs": torch.as_tensor(rb.obs[idx]),
            "next_obs": torch.as_tensor(rb.next_obs[idx]),
            "actions": torch.as_tensor(rb.actions[idx]),
            "rewards": torch.as_tensor(rb.rewards[idx]),
            "dones": torch.as_tensor(rb.dones[idx]),
        }
        alpha = float(log_alpha.detach().exp())
        y = soft_target(nets, data, alpha, args.gamma, torch.randn(TINY["batch"], 1))
        h = nets["encoder"](data["obs"])
        loss = sum(((nets[k](h, data["actions"]) - y) ** 2).mean() for k in ("qf1", "qf2"))
        q_opt.zero_grad()
        loss.backward()
        q_opt.step()
        if script in METHODS:
            loss = representation_loss(nets, data, args.gamma, torch.randperm(TINY["batch"]))
            for opt in repr_opts:
                opt.zero_grad()
            loss.backward()
            for opt in repr_opts:
                opt.step()
        if n % 2 == 0:
            with torch.no_grad():
                h = nets["encoder"](data["obs"])
            a, log_pi = squashed_sample(nets["actor"], h, torch.randn(TINY["batch"], 1))
            actor_loss = (alpha * log_pi - torch.min(nets["qf1"](h, a), nets["qf2"](h, a))).mean()
            actor_opt.zero_grad()
            actor_loss.backward()
            actor_opt.step()
            alpha_loss = -(log_alpha.exp() * (log_pi.detach() - 1.0)).mean()
            alpha_opt.zero_grad()
            alpha_loss.backward()
            alpha_opt.step()
        if n % 3 == 0:
            with torch.no_grad():
                for name in ("encoder", "qf1", "qf2"):
                    for p, tp in zip(nets[name].parameters(), nets[f"{name}_target"].parameters()):
                        tp.copy_(0.3 * p + 0.7 * tp)
    return {**nets, "log_alpha": log_alpha}


@by_script()
def test_three_updates_of_the_loop_match_the_schedule(script, tmp_path):
    module = MODULES[script]
    argv = [*LOOP_ARGS, *METHOD_ARGS[script], "--run-dir", str(tmp_path)]
    ns = run_in_process(script, argv)
    assert ns["num_updates"] == 3 and ns["target_entropy"] == -1.0
    expected = replay_updates(module, script, ns)
    torch.testing.assert_close(ns["log_alpha"], expected.pop("log_alpha"))
    for name, net in expected.items():
        for (key, got), want in zip(ns[name].state_dict().items(), net.state_dict().values()):
            torch.testing.assert_close(got, want, msg=f"{name}.{key}")


def optimizer_params(optimizer) -> set[int]:
    return {id(p) for group in optimizer.param_groups for p in group["params"]}


@pytest.fixture(scope="module")
def thousand_steps(tmp_path_factory):
    """One 1,000-step run per script (cached), on cart-poles cut by a 12-step time limit."""
    runs = {}
    make = envs.make_cartpole

    def short_cartpole(*a, **k):
        return gym.wrappers.TimeLimit(make(*a, **k).unwrapped, max_episode_steps=12)

    def run(script: str) -> dict:
        if script not in runs:
            argv = [
                *("--total-timesteps", "1000", "--learning-starts", "300", "--batch-size", "4"),
                *("--feature-dim", "4", "--hidden-dim", "4", "--eval-episodes", "1"),
                *("--eval-frequency", "1000", "--log-frequency", "500", "--policy-frequency", "3"),
                *("--lr-decay", "0.5", "--q-lr", "1e-3", "--policy-lr", "2e-3"),
                *("--alpha-lr", "3e-3", "--no-progress-bar", "--run-name", script),
                *("--run-dir", str(tmp_path_factory.mktemp("runs"))),
            ]
            if script in METHODS:
                argv += ["--transition-hidden-dim", "4", "--encoder-lr", "4e-3"]
                argv += ["--model-lr", "5e-3"]
            with pytest.MonkeyPatch.context() as patch:
                patch.setattr(envs, "make_cartpole", short_cartpole)
                runs[script] = run_in_process(script, argv)
        return runs[script]

    return run


@by_script()
def test_optimizers_frequencies_and_learning_rate_decay(script, thousand_steps):
    """1,000 steps, so the rates decay once (every 1,000 environment steps): each optimizer
    holds its networks' parameters, the critic and representation steps run at every update,
    the actor and alpha every 3rd, and every rate is its flag's value times 0.5."""
    ns = thousand_steps(script)
    owned = {
        "q_optimizer": (parameters(ns, "encoder", "qf1", "qf2"), 1000, 1e-3),
        "actor_optimizer": (parameters(ns, "actor"), 333, 2e-3),
        "a_optimizer": ([ns["log_alpha"]], 333, 3e-3),
    }
    if script in METHODS:
        _, encoder_side, model_side, _ = METHODS[script]
        owned["encoder_optimizer"] = (parameters(ns, *encoder_side), 1000, 4e-3)
        owned["model_optimizer"] = (parameters(ns, *model_side), 1000, 5e-3)
    assert len(ns["optimizers"]) == len(owned)
    for name, (params, steps, lr) in owned.items():
        optimizer = ns[name]
        assert optimizer_params(optimizer) == {id(p) for p in params}, name
        assert {float(optimizer.state[p]["step"]) for p in params} == {steps}, name
        assert [g["lr"] for g in optimizer.param_groups] == [pytest.approx(0.5 * lr)], name


@by_script()
def test_time_limit_ends_are_stored_as_not_done(script, thousand_steps):
    """With a 12-step time limit most episodes are cut by it: the buffer's done flag is 1 exactly
    where the stored next state is beyond the cart-pole's termination thresholds."""
    rb = thousand_steps(script)["rb"]
    state = rb.next_obs[: rb.size, :4]
    theta_limit = envs.SparseCartPoleEnv.theta_threshold_radians
    terminal = (np.abs(state[:, 0]) > 2.4) | (np.abs(state[:, 2]) > theta_limit)
    np.testing.assert_array_equal(rb.dones[: rb.size, 0], terminal.astype(np.float32))
    ends = np.flatnonzero(np.any(rb.next_obs[: rb.size - 1] != rb.obs[1 : rb.size], axis=1))
    truncated = ends[~terminal[ends]]
    assert len(truncated) > 10 and terminal.sum() > 0
