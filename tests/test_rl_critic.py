"""The critic's action gradient against the FIR plant's exact one, and the training options that
change what the critic learns (n-step returns, the bilinear head, past drives, the effort penalty)."""
import numpy as np
import pytest
import torch

from agents import rl_common as C
from plants.fir import load_fir_plant

torch.set_num_threads(1)


def _discounted_cost(weights, drives, gamma, n0):
    """sum_{n >= n0} gamma^(n - n0) ||y(n)||^2 of the FIR plant driven by ``drives`` (T, 5)."""
    from scipy.signal import lfilter

    y = np.stack([sum(lfilter(weights[o, i], [1.0], drives[:, i]) for i in range(5)) for o in range(4)], 1)
    disc = gamma ** np.arange(len(drives) - n0)
    return float((disc * (y[n0:] ** 2).sum(1)).sum()), y


def test_the_exact_action_gradient_is_the_finite_difference_of_the_discounted_return():
    w = load_fir_plant().weights.astype(np.float64)
    rng = np.random.default_rng(0)
    t, n0, gamma, du = 400, 200, 0.95, 1e-5
    drives = 0.1 * rng.standard_normal((t, 5))
    cost0, y = _discounted_cost(w, drives, gamma, n0)
    grad = C.exact_action_gradient(w, y[:, None, :], gamma)[n0, 0]      # (4,) dQ/da, Q = -cost
    for a in range(4):
        d = drives.copy()
        d[n0, 1 + a] += du
        fd = -(_discounted_cost(w, d, gamma, n0)[0] - cost0) / du
        assert grad[a] == pytest.approx(fd, rel=1e-4, abs=1e-9)


def test_the_gradient_check_scores_a_critic_built_from_the_exact_gradient_near_one_and_its_negative_near_minus_one():
    # a bilinear critic Q = a^T M obs whose M is the least-squares map from obs to the exact gradient
    w = load_fir_plant().weights
    from plants.envs import make_env

    env = make_env("fir", batch_size=16, scenario="noise", seed=777, max_steps=10**9)
    td = env.reset()
    obs, ys = [], []
    gen = torch.Generator().manual_seed(1)
    for _ in range(1500):
        td.set("action", 0.1 * torch.randn(16, 4, generator=gen))
        out, td = env.step_and_maybe_reset(td)
        obs.append(out.get("observation"))
        ys.append(out.get(("next", "observation"))[:, :4])
    g = C.exact_action_gradient(w, torch.stack(ys).double().numpy(), 0.95)
    s = torch.stack(obs)[:g.shape[0]].double().numpy()
    m, *_ = np.linalg.lstsq(s.reshape(-1, 200), g.reshape(-1, 4), rcond=None)
    m_t = torch.from_numpy(m).float()

    def critic(o, a):
        return (a * (o @ m_t)).sum(-1, keepdim=True)

    good = C.critic_gradient_check(critic, steps=1500, batch=16, seed=778)
    bad = C.critic_gradient_check(lambda o, a: -critic(o, a), steps=1500, batch=16, seed=778)
    assert good["cos_linear_actor"] > 0.95 and bad["cos_linear_actor"] < -0.95
    assert good["cos_linear_actor"] == pytest.approx(-bad["cos_linear_actor"])
    assert 0.5 < good["magnitude_ratio"] < 2.0
    flat = C.critic_gradient_check(lambda o, a: o.sum(-1, keepdim=True) + 0 * a.sum(-1, keepdim=True),
                                   steps=200, batch=4)
    assert flat["cos_linear_actor"] == 0.0 and flat["magnitude_ratio"] == 0.0
    # the internal-model observation: the same bilinear oracle fitted on d^ instead of y
    from agents.imc import DisturbanceObserver

    env = make_env("fir", batch_size=16, scenario="noise", seed=777, max_steps=10**9)
    td = env.reset()
    ob = DisturbanceObserver(w, 16)
    obs, ys = [], []
    for _ in range(1500):
        u = 0.1 * torch.randn(16, 4, generator=gen)
        td.set("action", u)
        out, td = env.step_and_maybe_reset(td)
        obs.append(torch.from_numpy(ob.observation()))
        ys.append(out.get(("next", "observation"))[:, :4])
        ob.push(ys[-1].numpy(), u.numpy())
    g = C.exact_action_gradient(w, torch.stack(ys).double().numpy(), 0.95)
    s = torch.stack(obs)[:g.shape[0]].double().numpy()
    m_d = torch.from_numpy(np.linalg.lstsq(s.reshape(-1, 200), g.reshape(-1, 4), rcond=None)[0]).float()
    imc = C.critic_gradient_check(lambda o, a: (a * (o @ m_d)).sum(-1, keepdim=True), steps=1500, batch=16,
                                  seed=778, observe="disturbance")
    assert imc["cos_linear_actor"] > 0.95 and 0.5 < imc["magnitude_ratio"] < 2.0


def test_n_step_transitions_carry_the_discounted_reward_sum_and_the_observation_n_steps_on():
    from tensordict import TensorDict

    rb = C.make_replay_buffer(1000, 8, n_step=3, gamma=0.5)
    b, t = 2, 10
    k = torch.arange(t).float().expand(b, t)
    td = TensorDict({"observation": k[..., None].clone(), "action": torch.zeros(b, t, 4),
                     ("next", "observation"): (k + 1)[..., None], ("next", "reward"): torch.ones(b, t, 1),
                     ("next", "done"): torch.zeros(b, t, 1, dtype=torch.bool),
                     ("next", "terminated"): torch.zeros(b, t, 1, dtype=torch.bool)}, [b, t])
    rb.extend(td)
    s = rb[:]
    assert s.shape[-1] == t - 3   # the last 3 steps wait for their future
    assert torch.all(s.get(("next", "observation")) == s.get("observation") + 3)
    assert torch.allclose(s.get(("next", "reward")), torch.full_like(s.get(("next", "reward")), 1 + 0.5 + 0.25))
    assert torch.all(s.get("steps_to_next_obs") == 3)


@pytest.mark.parametrize("opts", [dict(n_step=5, critic_bilinear=True, critic_past_actions=True, effort_weight=0.1)])
def test_ddpg_trains_with_n_step_returns_a_bilinear_critic_past_drives_and_an_effort_penalty(opts, tmp_path):
    from agents import ddpg
    from agents.mlp import actor_hash, load_actor

    cfg = ddpg.DDPGConfig(num_envs=8, total_steps=800, eval_every_steps=0, curve_every_steps=80, threads=1,
                          reward_scale=20.0, checkpoint_every_s=1e9, learning_starts=160, batch_size=32,
                          buffer_size=5000, critic_warmup_updates=10, select="final", **opts)
    res = ddpg.train(cfg, tmp_path / "d.ckpt", progress=False)
    assert res["updates"] > 0
    actor, _ = load_actor(C.actor_file_for(tmp_path / "d.ckpt"))
    assert actor_hash(actor) != actor_hash(C.make_actor(cfg))
    critic = C.make_critic(cfg)
    assert critic.net[0].in_features == 200 + 4 + 200 and critic.bilinear is not None
    assert torch.all(critic.bilinear.weight == 0)   # the head starts silent


def test_the_quadratic_critic_head_carries_the_past_drives_and_the_curvature_in_the_action():
    # a linear plant's Q is quadratic: dQ/da = N_y obs + N_u past + 2 R a. The bilinear head a^T W obs
    # has no past-drive and no a-a term; the quadratic head a^T W [obs, past, a] has both.
    from plants.errors import BadInput

    with pytest.raises(BadInput, match="alternatives"):
        C.CriticMLP(bilinear=True, quadratic=True)
    critic = C.CriticMLP(hidden=(8,), past_actions=True, quadratic=True)
    assert critic.bilinear.in2_features == 200 + 200 + 4 and torch.all(critic.bilinear.weight == 0)
    torch.nn.init.zeros_(critic.net[-1].weight)           # silence the MLP: Q is the head alone
    torch.manual_seed(0)
    with torch.no_grad():
        critic.bilinear.weight.normal_()
    obs, past = 0.1 * torch.randn(200), 0.3 * torch.randn(200)
    a = 0.2 * torch.randn(4)
    hess = torch.autograd.functional.hessian(lambda x: critic(obs, x, past).squeeze(), a)
    w_aa = critic.bilinear.weight[0, :, 400:] / 4.0       # a/2 on both sides
    assert torch.allclose(hess, w_aa + w_aa.T, atol=1e-5) and hess.abs().max() > 0.1
    g1 = torch.autograd.functional.jacobian(lambda x: critic(obs, x, past).squeeze(), a)
    g2 = torch.autograd.functional.jacobian(lambda x: critic(obs, x, 2 * past).squeeze(), a)
    assert (g1 - g2).abs().max() > 0.1                    # the gradient depends on the past drives


def test_the_concave_head_curves_q_down_in_every_drive_direction_whatever_its_weights():
    # critic_concave: the quadratic head's action-action block is -||L^T a||^2, so d2Q/da2 of the head
    # is -2 (hs/2)^2 L L^T, negative semi-definite for any L (a free block was measured with two
    # positive eigenvalues, agents/policies/README.md, "What the same actor does with an exact critic")
    from plants.errors import BadInput

    with pytest.raises(BadInput, match="needs critic_bilinear or critic_quadratic"):
        C.CriticMLP(concave=True)
    flat = C.CriticMLP(hidden=(8,), bilinear=True, concave=True, head_scale=2.0)
    torch.nn.init.zeros_(flat.net[-1].weight)
    hess = torch.autograd.functional.hessian(lambda x: flat(0.1 * torch.ones(200), x).squeeze(), torch.zeros(4))
    assert torch.allclose(hess, -2 * (2.0 / 2) ** 2 * 0.01 * torch.eye(4), atol=1e-6)   # bilinear + concave
    hs = 10.0
    critic = C.CriticMLP(hidden=(8,), past_actions=True, quadratic=True, concave=True, head_scale=hs)
    assert critic.bilinear.in2_features == 200 + 200 and torch.equal(critic.curvature, 0.1 * torch.eye(4))
    torch.nn.init.zeros_(critic.net[-1].weight)           # silence the MLP: Q is the head alone
    torch.manual_seed(1)
    obs, past, a = 0.1 * torch.randn(200), 0.3 * torch.randn(200), 0.2 * torch.randn(4)
    for _ in range(3):
        with torch.no_grad():
            critic.bilinear.weight.normal_()
            critic.curvature.normal_()
        hess = torch.autograd.functional.hessian(lambda x: critic(obs, x, past).squeeze(), a)
        lam = critic.curvature.detach()
        assert torch.allclose(hess, -2 * (hs / 2) ** 2 * lam @ lam.T, rtol=1e-4, atol=1e-3)
        assert torch.linalg.eigvalsh(hess).max() <= 1e-4 and hess.abs().max() > 1.0


def test_past_drives_are_recorded_newest_first_and_cleared_at_a_reset():
    from plants.envs import make_env

    col = C.Collect(make_env("fir", batch_size=2, scenario="noise", seed=0, max_steps=3), past_actions=True)
    col.start()
    a1, a2, a3 = (torch.full((2, 4), v) for v in (1.0, 2.0, 3.0))
    t1 = col.step(a1)
    assert torch.all(t1.get("past_actions") == 0) and torch.all(t1.get(("next", "past_actions"))[:, :4] == 1)
    t2 = col.step(a2)
    assert torch.all(t2.get(("next", "past_actions"))[:, :8] == torch.tensor([2.0] * 4 + [1.0] * 4))
    t3 = col.step(a3)                      # the episode ends (max_steps 3): the next one starts without control
    assert bool(t3.get(("next", "done")).all())
    assert torch.all(col.past == 0)


def test_the_linearised_loop_radius_says_when_a_policy_loop_goes_unstable():
    """linear_loop_radius: the shipped DDPG's loop on fir is stable (radius < 1) and reduces the
    vibration; the same policy with a 1.5x output layer crosses radius 1 and amplifies it."""
    from agents.mlp import load_actor
    from agents.rl_common import linear_loop_radius, quick_eval

    actor, _ = load_actor("agents/policies/ddpg.pt")
    nominal = linear_loop_radius(actor)
    assert nominal["radius"] < 1.0 and 0 < nominal["frequency_hz"] < 500
    assert (np.asarray(quick_eval(actor, "fir", "sim1", seconds=3, warmup_s=1)["rms_red_pct"]) > 50).all()
    out = [m for m in actor.net if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        out.weight.mul_(1.5)
    louder = linear_loop_radius(actor)
    assert louder["radius"] > 1.0 and np.isclose(louder["gain_norm"], 1.5 * nominal["gain_norm"], rtol=0.05)
    assert (np.asarray(quick_eval(actor, "fir", "sim1", seconds=3, warmup_s=1)["rms_red_pct"]) < 0).all()


def test_the_shield_on_two_models_takes_back_a_loop_that_only_the_second_sees_unstable():
    """loop_model="fir+fir-broadband": the loop must be inside on both. The shipped ddpg's loop is at
    0.9965 on ``fir`` and 1.0231 (24 Hz) on ``fir-broadband``: the shield on ``fir`` alone accepts it,
    on both (in either order) it goes back. A bad model name is refused before anything runs, and the
    tangent shield, which projects on one model's poles, refuses two."""
    from agents.ddpg import DDPGConfig
    from agents.mlp import load_actor
    from agents.rl_common import StabilityShield, check_config
    from plants.errors import BadInput

    verdicts = {}
    for models in ("fir", "fir+fir-broadband", "fir-broadband+fir"):
        actor, _ = load_actor("agents/policies/ddpg.pt")
        cfg = DDPGConfig(plant="fir", loop_model=models, loop_radius_max=0.999, loop_check_every=1,
                         critic_warmup_updates=0)
        check_config(cfg)
        shield = StabilityShield(actor, None, cfg, log=lambda m: None)
        shield.check(1)
        verdicts[models] = (shield.rollbacks, shield.last_radius)
    assert verdicts["fir"] == (0, None)
    for models in ("fir+fir-broadband", "fir-broadband+fir"):
        assert verdicts[models][0] == 1 and verdicts[models][1] == pytest.approx(1.0231, abs=1e-4)
    with pytest.raises(BadInput, match="fir-braodband"):
        check_config(DDPGConfig(loop_model="fir+fir-braodband", loop_radius_max=0.999))
    with pytest.raises(BadInput, match="projects on one model's poles"):
        StabilityShield(actor, None, DDPGConfig(loop_model="fir+fir-broadband", loop_radius_max=0.999,
                                                loop_shield="tangent"))


def test_the_stability_shield_takes_back_a_step_across_the_boundary():
    """loop_radius_max: a step that makes the linearised loop unstable is undone (the last accepted
    weights come back, the actor's Adam state is cleared and its learning rate halved); a step that
    keeps it stable is accepted. The rig is no FIR model: refused."""
    from agents.ddpg import DDPGConfig
    from agents.mlp import load_actor
    from agents.rl_common import StabilityShield
    from plants.errors import BadInput

    actor, _ = load_actor("agents/policies/ddpg.pt")
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    cfg = DDPGConfig(plant="fir", loop_radius_max=0.999, loop_check_every=1, critic_warmup_updates=0)
    said = []
    shield = StabilityShield(actor, opt, cfg, log=said.append)
    start = {k: v.clone() for k, v in actor.state_dict().items()}
    out = [m for m in actor.net if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        out.weight.mul_(1.5)                          # across the boundary (radius 1.005)
    shield.check(1)
    assert shield.rollbacks == 1 and shield.last_radius > 0.999 and "back to the last accepted" in said[0]
    assert all(torch.equal(v, start[k]) for k, v in actor.state_dict().items())
    assert opt.param_groups[0]["lr"] == 5e-4
    with torch.no_grad():
        out.weight.mul_(1.001)                        # a small step that stays inside
    shield.check(2)
    assert shield.rollbacks == 1 and shield.last_radius is None     # accepted: only its poles were counted
    assert shield.summary() == {"across": 1, "tangent": 0, "part": 0, "none": 0, "rollback": 1}
    shield.report()
    assert said[-1] == ("[shield] steps across the loop bound 0.999: 1; the tangent projection kept the rest of 0, "
                        "part was kept of 0, none of 0, back to the last accepted actor 1")
    last_weight = [k for k in start if k.endswith("weight")][-1]     # the output layer's
    assert torch.equal(shield.safe[last_weight], out.weight)
    with pytest.raises(BadInput, match="needs an FIR model to check the loop on; .rig.*set loop_model"):
        StabilityShield(actor, opt, DDPGConfig(plant="rig", loop_radius_max=0.99), log=said.append)


def test_the_projecting_shield_keeps_the_largest_part_of_the_step_that_stays_inside():
    """loop_shield="project": of a step across the boundary, the largest fraction 1/2..1/16 that keeps
    the linearised loop inside is kept (here the output layer ends between 1x and 1.5x), and the
    learning rate is left alone."""
    from agents.ddpg import DDPGConfig
    from agents.mlp import load_actor
    from agents.rl_common import StabilityShield, linear_loop_radius
    from plants.errors import BadInput

    actor, _ = load_actor("agents/policies/ddpg.pt")
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    cfg = DDPGConfig(plant="fir", loop_radius_max=0.999, loop_check_every=1, critic_warmup_updates=0,
                     loop_shield="project")
    shield = StabilityShield(actor, opt, cfg, log=lambda m: None)
    out = [m for m in actor.net if isinstance(m, torch.nn.Linear)][-1]
    w0 = out.weight.detach().clone()
    with torch.no_grad():
        out.weight.mul_(1.5)
    shield.check(1)
    ratio = float((out.weight.detach() / w0)[w0.abs() > 1e-6].mean())
    assert 1.0 < ratio < 1.5 and linear_loop_radius(actor)["radius"] <= 0.999
    assert opt.param_groups[0]["lr"] == 1e-3 and shield.rollbacks == 1
    with pytest.raises(BadInput, match="loop_shield"):
        StabilityShield(actor, opt, DDPGConfig(plant="fir", loop_radius_max=0.99, loop_shield="clip"))


def test_the_path_alignment_of_a_diagonal_plant_is_the_cosine_of_the_discounted_phase_error():
    # G_k = g_k I: S_gamma^H S = conj(s_gamma) s I, so the cosine is cos(arg s - arg s_gamma) (freqz oracle)
    from scipy.signal import freqz

    rng = np.random.default_rng(3)
    g = rng.standard_normal(50) * np.linspace(0.2, 1.0, 50)
    w = np.zeros((4, 5, 50))
    for i in range(4):
        w[i, 1 + i] = g
    f = np.array([45.0, 55.0, 70.0])
    for gamma in (0.9, 0.97, 1.0):
        _, s = freqz(g, worN=f, fs=1000.0)
        _, s_g = freqz(g * gamma ** np.arange(50), worN=f, fs=1000.0)
        assert C.discounted_path_alignment(w, gamma, f) == pytest.approx(np.cos(np.angle(s) - np.angle(s_g)), abs=1e-9)


def test_a_discount_of_095_turns_the_gradient_uphill_at_the_lower_band_edge_of_fir_and_099_does_not():
    # fir's secondary paths carry most of their energy at lags 40-49, where 0.95^k is 0.08-0.13: the
    # discounted critic's phase is then wrong by more than 90 degrees at 48-50 Hz (where the pure-DDPG
    # runs at gamma 0.95 drove a loop pole to the unit circle)
    w = load_fir_plant().weights
    edge = np.array([48.0, 49.0, 50.0])
    assert np.all(C.discounted_path_alignment(w, 0.95, edge) < 0)
    assert np.all(C.discounted_path_alignment(w, 0.99, np.arange(46.0, 63.0)) > 0.75)
    assert C.discounted_path_alignment(w, 1.0, np.arange(46.0, 63.0)) == pytest.approx(1.0, abs=1e-9)


def test_the_actor_can_see_the_sensors_at_its_own_scale_while_the_critic_keeps_obs_scale(tmp_path):
    # at obs_scale 10 the sensors' ~0.1 V reach the actor's first tanh layer at ~1, where it compresses;
    # actor_obs_scale = 1 keeps the actor near-linear there without shrinking the critic's inputs
    from agents.ddpg import DDPGConfig
    from agents.mlp import load_actor, save_actor

    cfg = DDPGConfig(actor_obs_scale=1.0, hidden=(16,))
    actor, critic = C.make_actor(cfg), C.make_critic(cfg)
    assert actor.obs_scale == 1.0 and critic.obs_scale == 10.0
    assert C.make_actor(DDPGConfig(hidden=(16,))).obs_scale == 10.0          # 0: the shared obs_scale
    save_actor(tmp_path / "a.pt", actor, "ddpg", {"command": "test"})
    back, _ = load_actor(tmp_path / "a.pt")
    obs = 0.1 * torch.randn(8, 200)
    assert back.obs_scale == 1.0 and torch.allclose(back(obs), actor(obs))


def test_a_periodic_evaluation_of_an_actor_past_the_shields_bound_is_not_selected():
    """The on-policy agents' shield checks every few updates, so an evaluation can fall on an actor past
    the bound. ``periodic_eval`` checks it (undoing nothing) and such an actor is never kept: the shipped
    ddpg is inside 0.999 on ``fir`` and past it on ``fir+fir-broadband`` (1.0231 at 24 Hz)."""
    from agents.mlp import load_actor
    from agents.reinforce import ReinforceConfig
    from agents.rl_common import Curve, StabilityShield, periodic_eval, selection_score

    kept = {}
    for models in ("fir", "fir+fir-broadband"):
        actor, _ = load_actor("agents/policies/ddpg.pt")
        before = {k: v.clone() for k, v in actor.state_dict().items()}
        cfg = ReinforceConfig(plant="fir", loop_model=models, loop_radius_max=0.999, eval_seconds=0.5)
        shield = StabilityShield(actor, None, cfg, log=lambda m: None)
        lines, evals = [], []
        best, _ = periodic_eval("reinforce", actor, cfg, 1000, 1.0, evals, Curve(), {"score": -np.inf}, None,
                                lines.append, shield=shield)
        ev = evals[0][1]
        kept[models] = (ev["shield_ok"], "state" in best, selection_score(ev))
        assert all(torch.equal(v, actor.state_dict()[k]) for k, v in before.items())   # nothing undone
        assert ("not eligible" in lines[0]) == (not ev["shield_ok"])
    assert kept["fir"][:2] == (True, True) and kept["fir"][2] > 90      # the clone's worst cell on sim1
    assert kept["fir+fir-broadband"] == (False, False, -np.inf)
