"""REINFORCE (agents/reinforce.py): the score-function estimate, its truncated returns, training,
checkpoints, and bad settings."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import rl_common as C
from agents.mlp import actor_hash, load_actor
from agents.reinforce import ReinforceConfig, Window, action_gradients, actor_loss, train
from plants.errors import BadInput

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
TINY = dict(num_envs=8, total_steps=8 * 20 * 12, window_steps=20, horizon=30, episode_steps=500,
            eval_every_steps=800, eval_seconds=0.5, curve_every_steps=320, threads=1, reward_scale=20.0,
            checkpoint_every_s=1e9, lr=1e-3)


def _train(tmp_path, **kw):
    cfg = ReinforceConfig(**{**TINY, **kw})
    out = tmp_path / "reinforce.ckpt"
    return train(cfg, out, progress=False), out, cfg


def test_the_estimate_is_the_gradient_of_the_expected_reward():
    """Score-function identity, with the leave-one-out baseline: one-step returns r = -(a - a*)^2 of
    a = mu + eps, eps ~ N(0, sigma^2) per drive, 20,000 rows in one group; the mean of eps A / sigma^2
    is d E[r] / d mu = -2 (mu - a*) per drive (4 standard errors)."""
    gen = torch.Generator().manual_seed(0)
    rows, sigma = 20_000, 0.1
    mu, target = torch.tensor([0.3, -0.2, 0.0, 0.5]), torch.tensor([0.1, 0.1, 0.1, 0.1])
    eps = sigma * torch.randn(1, rows, 4, generator=gen, dtype=torch.float64)
    ret = -((mu + eps - target) ** 2).sum(-1)                          # (T=1, rows)
    g = action_gradients(eps, ret, 1, sigma).double()[0]
    exact = -2 * (mu - target).double()
    se = g.std(0) / np.sqrt(rows)
    assert torch.all((g.mean(0) - exact).abs() < 4 * se), (g.mean(0), exact, se)
    assert torch.all(se < 0.1 * exact.abs().clamp_min(0.2))           # the check can tell the signs apart


def test_the_window_gives_each_sample_its_truncated_return_once():
    """Returns G_t = r_t + ... + r_{t+K-1}, handed out once each when complete, none across a clear."""
    cfg = ReinforceConfig(num_envs=2, window_steps=3, horizon=4)
    win = Window(cfg)
    r = torch.arange(1.0, 21.0)
    got = {}
    for n in range(20):
        win.push(torch.full((2, 200), float(n)), torch.zeros(2, 4), torch.stack([r[n], 10 * r[n]]))
        if (n + 1) % 3 == 0:
            done = win.complete()
            if done is not None:
                for obs, ret in zip(done[0][:, 0, 0].tolist(), done[2].tolist()):
                    assert int(obs) not in got
                    got[int(obs)] = ret
    assert sorted(got) == list(range(14))            # t + K <= 18 at the last complete() (n = 18)
    for t, ret in got.items():
        assert ret == pytest.approx([float(r[t:t + 4].sum()), float(10 * r[t:t + 4].sum())])
    win.clear()
    win.push(torch.zeros(2, 200), torch.zeros(2, 4), torch.ones(2))
    assert win.complete() is None


def test_the_small_signal_loss_has_the_networks_gradient_at_small_observations():
    """For the near-linear actor the Jacobian form of the loss gives the network's gradient where the
    tanh layers are linear (sensor signals of 10 mV), and both are zero-mean in g."""
    torch.manual_seed(0)
    actor = C.make_actor(ReinforceConfig())
    params = [p for n, p in actor.named_parameters() if not n.endswith("bias")]
    obs, g = 0.01 * torch.randn(512, 200), torch.randn(512, 4)
    a = torch.cat([x.flatten() for x in torch.autograd.grad(actor_loss(actor, obs, g, "network"), params)])
    b = torch.cat([x.flatten() for x in torch.autograd.grad(actor_loss(actor, obs, g, "small-signal"), params)])
    assert float(a @ b / a.norm() / b.norm()) > 0.9999
    assert float(b.norm() / a.norm()) == pytest.approx(1.0, abs=1e-3)


def test_reinforce_trains_end_to_end_and_writes_what_the_other_agents_write(tmp_path):
    res, out, cfg = _train(tmp_path, select="final")
    assert res["plant_steps"] == 1920 and res["updates"] == 12 - 1      # the first window's returns wait
    actor, meta = load_actor(C.actor_file_for(out))
    torch.manual_seed(0)
    assert actor_hash(actor) != actor_hash(C.make_actor(cfg))
    assert all(torch.all(p == 0) for n, p in actor.named_parameters() if n.endswith("bias"))
    rows = C.Curve(C.load_checkpoint(out, "reinforce")["extra"]["curve"]).rows
    losses = [r["loss_actor"] for r in rows if r["loss_actor"] != ""]
    assert len(losses) >= 2 and len(set(np.round(losses, 9))) > 1
    assert meta["agent"] == "reinforce" and meta["provenance"]["seed"] == 0
    assert res["time_to_tables"] is None and meta["provenance"]["time_to_tables"] is None   # 12 updates meet none
    assert out.with_suffix(".curve.csv").is_file() and out.with_suffix(".curve.png").is_file()
    assert res["shield"] == {"across": 0, "tangent": 0, "part": 0, "none": 0, "rollback": 0}


def test_a_seeded_reinforce_run_is_repeatable_and_resume_keeps_the_evaluation_schedule(tmp_path):
    for d in ("a", "b", "parts"):
        (tmp_path / d).mkdir()
    _, out_a, _ = _train(tmp_path / "a", seed=3, select="final")
    _, out_b, _ = _train(tmp_path / "b", seed=3, select="final")
    assert actor_hash(load_actor(C.actor_file_for(out_a))[0]) == actor_hash(load_actor(C.actor_file_for(out_b))[0])
    _, parts, cfg = _train(tmp_path / "parts", seed=3, total_steps=960, select="final")
    ck = C.load_checkpoint(parts, "reinforce")
    fresh = C.make_actor(cfg)
    fresh.load_state_dict(ck["state"]["actor"])
    obs = 0.1 * torch.randn(16, 200)
    shipped = load_actor(C.actor_file_for(parts))[0]
    np.testing.assert_allclose(fresh(obs).detach().numpy(), shipped(obs).detach().numpy(), atol=1e-6)
    train(ReinforceConfig(**{**ck["config"], "total_steps": 1920}), parts, resume=True, progress=False)
    sched = lambda out: [s for s, _ in C.load_checkpoint(out, "reinforce")["extra"]["evals"]]  # noqa: E731
    assert sched(parts) == sched(out_a) == [800, 1600]


def test_the_shield_holds_reinforce_inside_the_bound(tmp_path):
    """A bound below the starting loop's radius, checked at every update: every step goes back, so the
    actor file holds the initial weights."""
    _, out, cfg = _train(tmp_path, select="final", loop_radius_max=0.5, loop_check_every=1)
    torch.manual_seed(0)
    start = C.make_actor(cfg)
    assert C.linear_loop_radius(start)["radius"] > 0.5
    assert actor_hash(load_actor(C.actor_file_for(out))[0]) == actor_hash(start)


def test_reinforce_reduces_every_sensors_rms_on_sim1_after_100_updates(tmp_path):
    """The learning signal on the paper's plant: 100 updates of 64 rows x 100 samples (0.64 M
    plant-steps, ~10 s) from the near-zero actor; the final actor cuts every sensor's sim1 RMS by more
    than 10 % (session 17 measured 24-26 % at lr 1e-4 in the experiment script)."""
    cfg = ReinforceConfig(total_steps=64 * 100 * 103, lr=1e-4, lr_end_fraction=0.0, threads=1, eval_every_steps=0,
                          select="final", checkpoint_every_s=1e9, seed=1)
    res = train(cfg, tmp_path / "r.ckpt", progress=False)
    ev = C.quick_eval(load_actor(C.actor_file_for(tmp_path / "r.ckpt"))[0], "fir", "sim1", 2.0)
    assert res["updates"] == 100 and ev["stable"]
    assert min(ev["rms_red_pct"]) > 10.0, ev["rms_red_pct"]


@pytest.mark.parametrize("setting, message", [
    (dict(gradient="exact"), "gradient must be one of"),
    (dict(exciter_groups=0), "needs exciter_groups"),
    (dict(horizon=450, window_steps=100), "must fit in an episode"),
    (dict(explore_white_v=0.0), "explore_white_v must be > 0"),
    (dict(gamma=0.99), "does not use gamma"),
    (dict(bc_teacher="lqg"), "does not use bc_teacher"),
])
def test_reinforce_refuses_settings_it_cannot_run(setting, message, tmp_path):
    with pytest.raises(BadInput, match=message):
        _train(tmp_path, **setting)


def test_robust_selection_scores_the_selection_plant_at_every_periodic_evaluation(tmp_path):
    """``select_plant``: each periodic evaluation also runs ``select_members`` members of that plant, and
    the actor kept is the best by ``selection_score`` (min of nominal and worst member)."""
    cfg = ReinforceConfig(total_steps=64 * 100 * 103, lr=1e-4, lr_end_fraction=0.0, threads=1,
                          eval_every_steps=64 * 100 * 40, eval_seconds=1.0, checkpoint_every_s=1e9, seed=1,
                          select_plant="perturbed:easy", select_members=2)
    out = tmp_path / "r.ckpt"
    res = train(cfg, out, progress=False)
    sel = res["final_eval"]["select"]
    assert np.isfinite(sel["worst_member_psd_pct"]) and np.isfinite(sel["worst_member_rms_pct"])
    assert "2 perturbed:easy members" in res["selected"]     # an eligible evaluation was kept
    assert C.selection_score(res["best_eval"]) >= C.selection_score(res["final_eval"]) > 0
    assert load_actor(C.actor_file_for(out))[1]["provenance"]["selected"] == res["selected"]


def test_a_loop_outside_the_selection_bound_is_never_selected(tmp_path):
    """``select_loop_radius_max``: with a bound no loop meets (0.5; the near-zero actor's loop on `fir`
    is at ~0.99) no periodic evaluation is eligible and the final actor is written; with 1.0 the same
    seeded run keeps one, and the bound's check is in its record."""
    def run(bound, sub):
        cfg = ReinforceConfig(total_steps=64 * 100 * 83, lr=1e-4, lr_end_fraction=0.0, threads=1,
                              eval_every_steps=64 * 100 * 40, eval_seconds=1.0, checkpoint_every_s=1e9, seed=1,
                              select_plant="fir", select_members=1, select_loop_radius_max=bound)
        (tmp_path / sub).mkdir()
        return train(cfg, tmp_path / sub / "r.ckpt", progress=False)

    strict, loose = run(0.5, "a"), run(1.0, "b")
    assert strict["selected"] == "final" and strict["final_eval"]["select"]["loop_ok"] is False
    assert "loop on fir inside 1.0" in loose["selected"] and loose["best_eval"]["select"]["loop_ok"] is True
    assert 0.5 < loose["best_eval"]["select"]["loop"]["radius"] <= 1.0


def test_train_command_refuses_an_unknown_gradient_with_exit_status_2(tmp_path):
    p = subprocess.run([sys.executable, "-m", "bench.cli", "train", "reinforce", "--set", "gradient=exact",
                        "--out", str(tmp_path / "x.ckpt")], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 2 and "gradient must be one of" in p.stderr
    assert not (tmp_path / "x.ckpt").exists()


def test_domain_randomised_reinforce_shields_on_the_nominal_model_it_is_told(tmp_path):
    """On ``perturbed:easy`` (a member per row) the shield has no single model to check the loop on:
    refused with a hint, and with ``loop_model=fir`` the run trains and its shield held every step
    (a bound below the start's radius, as above, keeps the initial actor)."""
    with pytest.raises(BadInput, match="set loop_model"):
        _train(tmp_path, plant="perturbed:easy")
    res, out, cfg = _train(tmp_path, plant="perturbed:easy", loop_model="fir", select="final")
    assert res["plant_steps"] == 1920 and res["shield"]["across"] == 0
    assert load_actor(C.actor_file_for(out))[1]["provenance"]["plant"] == "perturbed:easy"
    _, out, cfg = _train(tmp_path, plant="perturbed:easy", loop_model="fir", select="final", loop_radius_max=0.5,
                         loop_check_every=1)
    torch.manual_seed(0)
    start = C.make_actor(cfg)          # before load_actor, whose module draws from the RNG too
    assert actor_hash(load_actor(C.actor_file_for(out))[0]) == actor_hash(start)
