"""The internal-model observation (agents.imc): on its own model, the actor sees the exciter's
vibration alone, whatever it drives; the frozen controller builds the same history; files record it."""
import numpy as np
import pytest
import torch

from agents import rl_common as C
from agents.imc import DisturbanceObserver
from agents.mlp import ActorController, load_actor, save_actor
from plants.errors import BadInput
from plants.registry import design_model_weights, make_plant


def test_on_its_own_model_the_training_observation_is_the_exciters_vibration_whatever_the_drives():
    """Collect with the observer on fir, random 0.3 V drives and an episode reset at step 300: every
    (next) observation equals the sensors of the same env run with zero drives, exactly up to float32."""
    from plants.envs import make_env

    w = design_model_weights("fir")
    driven = C.Collect(make_env("fir", batch_size=3, scenario="noise", seed=5, max_steps=300),
                       observer=DisturbanceObserver(w, 3))
    quiet = C.Collect(make_env("fir", batch_size=3, scenario="noise", seed=5, max_steps=300))
    driven.start()
    quiet.start()
    g = torch.Generator().manual_seed(0)
    worst, scale = 0.0, 0.0
    for _ in range(450):
        u = 0.3 * torch.randn(3, 4, generator=g)
        a = driven.step(u)
        b = quiet.step(torch.zeros(3, 4))
        assert torch.equal(a.get(("next", "done")), b.get(("next", "done")))
        for key in ("observation", ("next", "observation")):
            worst = max(worst, float((a.get(key) - b.get(key)).abs().max()))
        scale = max(scale, float(b.get(("next", "observation")).abs().max()))
        moved = float((a.get(("next", "reward")) - b.get(("next", "reward"))).abs().max())
    assert worst <= 1e-5 * scale and scale > 0.01
    assert moved > 0                       # the drives did change the sensors; the observation removed it


def test_the_frozen_controller_sees_the_same_disturbance_history_in_the_evaluation_loop():
    """ActorController of a disturbance actor, in the loop on fir (u(n) from y(n-1)): its observation
    is the exciter-only sensor history, and the drives it returns are its actor's."""
    torch.manual_seed(0)
    actor = C.make_actor(C.CommonConfig())
    with torch.no_grad():
        actor.net[-1].weight.mul_(100)         # drives of ~0.1-1 V, so the model part is not small
    actor.observe, actor.observe_model = "disturbance", "fir"
    ctl = ActorController(actor)
    ctl.reset(2)
    plant, quiet = make_plant("fir", batch_size=2), make_plant("fir", batch_size=2)
    plant.reset()
    quiet.reset()
    rng = np.random.default_rng(1)
    y, yq = np.zeros((2, 4)), np.zeros((2, 4))
    hist = np.zeros((2, 50, 4))
    peak_u = 0.0
    for _ in range(300):
        u = ctl.step(y)
        hist[:, 1:] = hist[:, :-1]
        hist[:, 0] = yq
        assert np.allclose(ctl.observation(), hist.reshape(2, 200), atol=1e-6)
        x0 = rng.standard_normal(2) * 0.5
        y = plant.step(np.column_stack([x0, u]))
        yq = quiet.step(np.column_stack([x0, np.zeros((2, 4))]))
        peak_u = max(peak_u, float(np.abs(u).max()))
    assert peak_u > 0.05


def test_an_actor_file_records_what_it_observes_and_the_c_export_refuses_the_disturbance_kind(tmp_path):
    torch.manual_seed(0)
    actor = C.make_actor(C.CommonConfig())
    save_actor(tmp_path / "s.pt", actor, "ddpg", {})
    assert load_actor(tmp_path / "s.pt")[0].observe == "sensors"
    actor.observe, actor.observe_model = "disturbance", "fir"
    save_actor(tmp_path / "d.pt", actor, "ddpg", {})
    back, meta = load_actor(tmp_path / "d.pt")
    assert (back.observe, back.observe_model) == ("disturbance", "fir") and meta["observe"]["model"] == "fir"
    from agents.mlp import actor_hash

    assert actor_hash(back) == actor_hash(actor) != actor_hash(load_actor(tmp_path / "s.pt")[0])
    payload = torch.load(tmp_path / "d.pt", weights_only=True)
    payload["observe"] = {"kind": "accelerations"}
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(BadInput, match="unknown observation"):
        load_actor(tmp_path / "bad.pt")
    from deploy.export import export_controller

    with pytest.raises(BadInput, match="carries no model"):
        export_controller(str(tmp_path / "d.pt"), tmp_path / "c")
    assert not (tmp_path / "c").exists()


def test_the_disturbance_observation_is_refused_without_an_fir_model_or_with_a_shield():
    from agents.ddpg import DDPGConfig

    for bad, match in ((dict(plant="ode"), "FIR training plant"), (dict(plant="perturbed:easy"), "FIR training plant"),
                       (dict(loop_radius_max=0.999), "loop_radius_max"), (dict(observe="raw"), "observe must be"),
                       (dict(bc_teacher="lqg"), "bc_teacher")):
        with pytest.raises(BadInput, match=match):
            C.make_observer(DDPGConfig(**{"observe": "disturbance", **bad}))


def test_ddpg_trains_on_the_disturbance_observation_and_its_file_says_so(tmp_path):
    from agents import ddpg

    cfg = ddpg.DDPGConfig(num_envs=8, total_steps=800, eval_every_steps=400, eval_seconds=0.5, curve_every_steps=80,
                          threads=1, reward_scale=20.0, checkpoint_every_s=1e9, learning_starts=160, batch_size=32,
                          buffer_size=5000, explore_anneal_steps=400, critic_warmup_updates=10,
                          observe="disturbance", select="final")
    res = ddpg.train(cfg, tmp_path / "d.ckpt", progress=False)
    actor, meta = load_actor(C.actor_file_for(tmp_path / "d.ckpt"))
    assert res["plant_steps"] >= 800 and (actor.observe, actor.observe_model) == ("disturbance", "fir")
    assert meta["provenance"]["config"]["observe"] == "disturbance"
    assert all(len(ev["rms_red_pct"]) == 4 and "loop" not in ev for _, ev in
               C.load_checkpoint(tmp_path / "d.ckpt", "ddpg")["extra"]["evals"])
