"""RL agents (agents/ddpg.py, td3.py, sac.py, ppo.py), their checkpoints, and the shipped policies."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import rl_common as C
from agents.mlp import actor_hash, load_actor
from plants.errors import BadInput

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
TINY = dict(num_envs=8, total_steps=800, eval_every_steps=400, eval_seconds=0.5, curve_every_steps=80,
            threads=1, reward_scale=20.0, checkpoint_every_s=1e9)
OFF = dict(learning_starts=160, batch_size=32, buffer_size=5000, explore_anneal_steps=400, critic_warmup_updates=10)


def _train(agent, tmp_path, **kw):
    import importlib

    mod = importlib.import_module(f"agents.{agent}")
    cls = {"ddpg": "DDPGConfig", "td3": "TD3Config", "sac": "SACConfig", "ppo": "PPOConfig"}[agent]
    extra = dict(rollout_steps=20, minibatch=40, epochs=2) if agent == "ppo" else OFF
    if agent == "sac":   # SAC explores by its own policy and refuses the explore_* settings
        extra = {k: v for k, v in extra.items() if not k.startswith("explore_")}
    cfg = getattr(mod, cls)(**{**TINY, **extra, **kw})
    out = tmp_path / f"{agent}.ckpt"
    res = mod.train(cfg, out, progress=False)
    return res, out, cfg


@pytest.mark.parametrize("agent", ["ddpg", "td3", "sac", "ppo"])
def test_each_agent_trains_end_to_end_and_its_loss_moves(agent, tmp_path):
    from agents.mlp import actor_hash

    res, out, cfg = _train(agent, tmp_path, select="final")
    assert res["plant_steps"] >= 800 and res["updates"] > 0
    actor, _ = load_actor(C.actor_file_for(out))
    torch.manual_seed(0)
    assert actor_hash(actor) != actor_hash(C.make_actor(cfg))  # the actor moved off its initialisation
    biases = [p for n, p in actor.named_parameters() if n.endswith("bias")]
    assert all(torch.all(b == 0) for b in biases)   # actor_bias False: biases stay 0 (no DC offset)
    rows = C.Curve(C.load_checkpoint(out, agent)["extra"]["curve"]).rows
    crit = [r["loss_critic"] for r in rows if r["loss_critic"] != ""]
    assert len(crit) >= 2 and len(set(np.round(crit, 9))) > 1
    _, meta = load_actor(C.actor_file_for(out))
    assert meta["agent"] == agent and meta["provenance"]["seed"] == 0
    # the summary and the provenance say when the tables were met: a few hundred steps meet none
    assert res["time_to_tables"] is None and meta["provenance"]["time_to_tables"] is None
    from plants.machine import machine_info
    assert meta["provenance"]["machine"] == machine_info()  # trainings are bit-reproducible per CPU only
    assert out.with_suffix(".curve.csv").is_file() and out.with_suffix(".curve.png").is_file()


def test_a_seeded_run_is_repeatable(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _, out_a, _ = _train("ddpg", tmp_path / "a", seed=3)
    _, out_b, _ = _train("ddpg", tmp_path / "b", seed=3)
    a, _ = load_actor(C.actor_file_for(out_a))
    b, _ = load_actor(C.actor_file_for(out_b))
    assert actor_hash(a) == actor_hash(b)


def test_a_run_named_with_a_dot_keeps_its_whole_name_for_its_actor_file_and_curve(tmp_path):
    """``--out runs/ddpg-g0.99-s0.ckpt`` and ``--out runs/ddpg-g0.999-s0.ckpt`` used to write one learning
    curve, ``runs/ddpg-g0.curve.csv``: ``Path.with_suffix`` took ``.99-s0`` for the name's suffix."""
    from agents import ddpg

    a, b = tmp_path / "d-g0.99-s0.ckpt", tmp_path / "d-g0.999-s0.ckpt"
    assert C.curve_files_for(a) == (tmp_path / "d-g0.99-s0.curve.csv", tmp_path / "d-g0.99-s0.curve.png")
    assert C.curve_files_for(b)[0] == tmp_path / "d-g0.999-s0.curve.csv"
    assert C.actor_file_for(a) == tmp_path / "d-g0.99-s0.pt"
    assert C.actor_file_for(tmp_path / "d.pt") == tmp_path / "d.actor.pt"
    assert C.actor_file_for(tmp_path / "d-g0.99") == tmp_path / "d-g0.99.pt"   # appended, not replacing .99
    for out in (a, b):
        ddpg.train(ddpg.DDPGConfig(**{**TINY, **OFF, "total_steps": 240}), out, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        f"d-g0.{x}-s0.{ext}" for x in ("99", "999") for ext in ("ckpt", "pt", "curve.csv", "curve.png"))


def test_the_learning_curve_png_is_redrawn_only_when_it_would_change(tmp_path):
    """The CSV is rewritten at every checkpoint; the PNG (0.4-0.7 s to draw) only for new rows, another
    run name, or a PNG that is gone."""
    curve = C.Curve()
    curve.add(plant_steps=80, wall_s=1.0, mean_reward_scaled=-1.0)
    csv_path, png = curve.write(tmp_path / "r.ckpt")
    first = png.stat().st_mtime_ns
    png.write_bytes(b"marker")                  # what a redraw would overwrite
    curve.write(tmp_path / "r.ckpt")
    assert png.read_bytes() == b"marker" and csv_path.read_text().count("\n") == 2
    curve.add(plant_steps=160, wall_s=2.0, mean_reward_scaled=-0.9)
    curve.write(tmp_path / "r.ckpt")
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_mtime_ns >= first
    png.unlink()
    curve.write(tmp_path / "r.ckpt")
    assert png.read_bytes()[:4] == b"\x89PNG"
    _, other = curve.write(tmp_path / "s.ckpt")
    assert other.name == "s.curve.png" and other.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("agent", ["ddpg", "ppo"])
def test_periodic_checkpoints_do_not_change_the_training(agent, tmp_path):
    """The run is a function of its seed, not of the wall clock: writing the checkpoint and the actor
    file at every loop iteration gives the same actor as never writing them mid-run (the actor file
    used to be built by a fresh module whose initialisation drew from the run's RNG)."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    # 480 plant-steps: past the first updates (160) and the evaluation at 400, a checkpoint at every step
    _, out_a, _ = _train(agent, tmp_path / "a", seed=3, checkpoint_every_s=0.0, total_steps=480)
    _, out_b, _ = _train(agent, tmp_path / "b", seed=3, checkpoint_every_s=1e9, total_steps=480)
    a, _ = load_actor(C.actor_file_for(out_a))
    b, _ = load_actor(C.actor_file_for(out_b))
    assert actor_hash(a) == actor_hash(b)


def test_checkpoint_round_trips_and_resume_continues(tmp_path):
    from agents.ddpg import DDPGConfig, make_agent

    res, out, cfg = _train("ddpg", tmp_path, select="final")
    ck = C.load_checkpoint(out, "ddpg")
    fresh = make_agent(DDPGConfig(**ck["config"]))
    fresh["loss"].load_state_dict(ck["state"]["loss"])
    shipped, _ = load_actor(C.actor_file_for(out))
    obs = torch.randn(16, 200) * 0.1
    fresh["loss"].actor_network_params.to_module(fresh["loss"].actor_network)
    np.testing.assert_allclose(fresh["actor"](obs).detach().numpy(), shipped(obs).detach().numpy(), atol=1e-6)
    from agents.ddpg import train

    res2 = train(DDPGConfig(**{**ck["config"], "total_steps": 1200}), out, resume=True, progress=False)
    assert res2["plant_steps"] >= 1200


@pytest.mark.parametrize("agent", ["ddpg", "td3", "sac"])
def test_a_resumed_run_does_not_freeze_the_actor_for_a_second_critic_warm_up(agent, tmp_path):
    """The actor waits ``critic_warmup_updates`` updates once per run, not once per resume: 800 steps
    (8 rows, updates from step 160) give 80 updates, past the warm-up of 10; a resume that restarted
    the count would keep the actor frozen through its next 10 updates (80 steps)."""
    import importlib

    mod = importlib.import_module(f"agents.{agent}")
    _, out, cfg = _train(agent, tmp_path, select="final")
    ck = C.load_checkpoint(out, agent)
    assert ck["extra"]["updates"] > cfg.critic_warmup_updates
    before, _ = load_actor(C.actor_file_for(out))
    mod.train(type(cfg)(**{**ck["config"], "total_steps": 880}), out, resume=True, progress=False)
    after, _ = load_actor(C.actor_file_for(out))
    assert C.load_checkpoint(out, agent)["extra"]["updates"] <= ck["extra"]["updates"] + cfg.critic_warmup_updates
    assert actor_hash(before) != actor_hash(after)


@pytest.mark.parametrize("agent", ["ddpg", "ppo"])
def test_a_resumed_run_keeps_the_evaluation_schedule_of_an_uninterrupted_one(agent, tmp_path):
    """Evaluations fall due at the first step count >= k * eval_every_steps, resumed or not (the
    trajectory itself is not bit-identical after a resume: the env restarts with a new episode)."""
    import importlib

    mod = importlib.import_module(f"agents.{agent}")
    (tmp_path / "whole").mkdir()
    (tmp_path / "parts").mkdir()
    _, whole, _ = _train(agent, tmp_path / "whole", total_steps=1200)
    _, parts, cfg = _train(agent, tmp_path / "parts", total_steps=560)
    first = [s for s, _ in C.load_checkpoint(parts, agent)["extra"]["evals"]]
    mod.train(type(cfg)(**{**C.load_checkpoint(parts, agent)["config"], "total_steps": 1200}), parts, resume=True,
              progress=False)
    sched = lambda out: [s for s, _ in C.load_checkpoint(out, agent)["extra"]["evals"]]  # noqa: E731
    assert len(first) == 1 and first[0] >= 400
    assert sched(parts) == sched(whole) and len(sched(whole)) == 3, (sched(parts), sched(whole))


def test_ppo_anneal_lr_lowers_every_learning_rate_linearly_to_zero(tmp_path):
    """anneal_lr (CleanRL's schedule): before each rollout's updates, lr = base * (1 - steps / total);
    tiny PPO: 8 rows x 20 steps = 160 per rollout, 800 steps, so the last rollout starts at 640."""
    _, out, cfg = _train("ppo", tmp_path, anneal_lr=True, lr=1e-3, lr_actor=2e-4)
    groups = C.load_checkpoint(out, "ppo")["state"]["opt"]["param_groups"]
    assert [g["lr"] for g in groups] == pytest.approx([1e-3 * (1 - 640 / 800), 2e-4 * (1 - 640 / 800)], rel=1e-12)
    (tmp_path / "constant").mkdir()
    _, out2, _ = _train("ppo", tmp_path / "constant", lr=1e-3, lr_actor=2e-4)
    assert [g["lr"] for g in C.load_checkpoint(out2, "ppo")["state"]["opt"]["param_groups"]] == [1e-3, 2e-4]


def test_actions_never_leave_two_volts():
    actor = C.make_actor(C.CommonConfig())
    with torch.no_grad():
        for p in actor.parameters():
            p.normal_(0, 3)
    a = C.act(actor, np.random.default_rng(0).normal(0, 100, (64, 200)))
    assert np.all(np.abs(a) <= 2.0)


def test_bad_checkpoints_and_observations_are_bad_input(tmp_path):
    res, out, _ = _train("ddpg", tmp_path)
    with pytest.raises(BadInput, match="agent 'ddpg', not 'td3'"):
        C.load_checkpoint(out, "td3")
    broken = tmp_path / "broken.ckpt"
    broken.write_bytes(out.read_bytes()[:1000])
    with pytest.raises(BadInput, match="not a readable checkpoint"):
        C.load_checkpoint(broken, "ddpg")
    broken.write_bytes(b"")
    with pytest.raises(BadInput, match="not a readable checkpoint"):
        C.load_checkpoint(broken, "ddpg")
    with pytest.raises(BadInput, match="200 values"):
        C.act(C.make_actor(C.CommonConfig()), np.zeros((2, 199)))


def test_train_command_refuses_an_unknown_agent_with_exit_status_2():
    p = subprocess.run([sys.executable, "-m", "bench.cli", "train", "a2c", "--plant", "fir"], cwd=ROOT,
                       capture_output=True, text=True)
    assert p.returncode == 2 and "unknown agent 'a2c'" in p.stderr


def _avcbench(capsys, *args) -> tuple[int, str]:
    """``avcbench ARGS`` in this process (a new interpreter importing torch costs 5-8 s on the 2-core
    VM; ``test_train_command_refuses_an_unknown_agent_with_exit_status_2`` runs the real one):
    (exit status, stderr)."""
    from bench.cli import main as cli_main

    capsys.readouterr()
    try:
        cli_main([str(a) for a in args])
        code = 0
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err


def test_train_command_refuses_a_resume_that_asks_for_another_config(tmp_path, capsys):
    """--resume continues the checkpoint's config: a --set, --plant or --seed that differs from it is
    refused (exit 2, the checkpoint untouched) rather than dropped; one that matches is accepted."""
    _, out, cfg = _train("ddpg", tmp_path)
    before = out.read_bytes()

    def run(*args):
        return _avcbench(capsys, "train", "ddpg", "--out", str(out), "--resume", "--quiet", *args)

    for args, what in ((["--set", "gamma=0.5"], "gamma=0.5"), (["--plant", "ode"], "plant='ode'"),
                       (["--seed", "7"], "seed=7")):
        code, err = run(*args)
        assert code == 2 and what in err and "own config" in err, (args, err)
        assert len(err.strip().splitlines()) == 1 and out.read_bytes() == before
    code, err = run("--set", f"gamma={cfg.gamma}", "--seed", str(cfg.seed), "--steps", str(cfg.total_steps))
    assert code == 0, err


def test_a_set_given_again_overrides_the_earlier_value_and_says_so(capsys):
    """A settings file followed by a change (``--set gamma=0.99 ... --set gamma=0.999``) trains at the
    last value, and the override is named on stderr; the same value twice is not remarked on."""
    from agents.ddpg import DDPGConfig
    from bench.commands.train import _parse_sets

    got = _parse_sets(DDPGConfig, ["gamma=0.99", "n_step=50", "gamma=0.999", "n_step=50"])
    assert got == {"gamma": 0.999, "n_step": 50}
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["--set gamma given again: 0.999 overrides 0.99"]


def test_a_whole_number_in_float_notation_sets_an_integer_setting_and_a_fraction_is_refused():
    """``--set total_steps=4e6`` is 4,000,000 plant-steps; ``--set num_envs=2.5`` is refused, naming it."""
    from agents.ddpg import DDPGConfig
    from agents.rl_common import config_from_dict, check_config
    from bench.commands.train import _parse_sets

    got = _parse_sets(DDPGConfig, ["total_steps=4e6", "gamma=1e0", "tau=5e-3"])
    assert got == {"total_steps": 4_000_000, "gamma": 1.0, "tau": 0.005}
    assert type(got["total_steps"]) is int and type(got["gamma"]) is float
    check_config(config_from_dict(DDPGConfig, got))
    with pytest.raises(BadInput, match="num_envs must be an integer, got 2.5"):
        check_config(config_from_dict(DDPGConfig, _parse_sets(DDPGConfig, ["num_envs=2.5"])))


def test_train_command_refuses_resuming_another_agents_checkpoint(tmp_path, capsys):
    _, out, _ = _train("ddpg", tmp_path)
    before = out.read_bytes()
    code, err = _avcbench(capsys, "train", "td3", "--out", out, "--resume")
    assert code == 2 and "not 'td3'" in err and len(err.strip().splitlines()) == 1
    assert out.read_bytes() == before


# The policies this revision ships (agents/policies/README.md). A listed file that is missing fails;
# a .pt file in the folder that is not listed fails too, so the list and the folder cannot drift apart.
SHIPPED = ("ddpg", "td3", "sac", "ppo", "ddpg-dr", "td3-dr", "reinforce", "reinforce-bb")
POLICY_DIR = ROOT / "agents" / "policies"


def test_the_policy_folder_holds_exactly_the_listed_policies():
    assert sorted(p.stem for p in POLICY_DIR.glob("*.pt")) == sorted(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_policy_reduces_every_sensor_rms_on_sim1(name):
    from agents.mlp import ActorController
    from bench.evaluate import evaluate

    actor, meta = load_actor(POLICY_DIR / f"{name}.pt")
    prov = meta["provenance"]
    assert meta["agent"] == name and prov["command"] and "wall_time_s" in prov and "seed" in prov
    ev = evaluate(ActorController(actor, name), plant="fir", scenario="sim1", seconds=5.0, warmup=1.0)
    res = ev.results[0]
    assert res["stable"]
    assert all(r > 0 for r in res["rms"]["reduction_pct"]), res["rms"]["reduction_pct"]


def test_embedded_linear_map_reproduces_the_least_squares_gain():
    """The lsq-embed warm start: a 3 x 200 tanh actor reproduces obs @ K at sensor-sized observations."""
    g = np.random.default_rng(1)
    obs = g.normal(0, 0.05, (4000, 200))
    k = g.normal(0, 0.2, (200, 4))
    drives = obs @ k
    actor = C.make_actor(C.CommonConfig())
    res = C.embed_linear_map(actor, obs, drives, scale=0.05)
    assert res < 1e-12
    test_obs = g.normal(0, 0.05, (256, 200))
    want = test_obs @ k
    got = actor(torch.from_numpy(test_obs).float()).detach().numpy()
    assert np.sqrt(((got - want) ** 2).mean()) < 0.03 * np.sqrt((want ** 2).mean())


def test_a_small_ridge_embeds_the_ode_designed_lqg_that_plain_least_squares_cannot():
    """On ``ode`` the sensors are ~5 mV and their 50 lags nearly collinear: the plain least-squares map
    is large and its float32 tanh embedding far off the teacher; a relative ridge of 1e-6 keeps it on."""
    from agents.base import DesignContext
    from agents.registry import make_controller

    teacher = make_controller("lqg", DesignContext(model="ode", plant="ode", scenario="noise", batch_size=4, seed=5000))
    obs, drives = C.teacher_rollout(teacher, "ode", "noise", rows=4, steps=1500, seed=5000, probe_v=0.05)
    obs, drives = obs.astype(np.float64), drives.astype(np.float64)
    errs = {}
    for ridge in (0.0, 1e-6):
        actor = C.make_actor(C.CommonConfig())
        C.embed_linear_map(actor, obs, drives, scale=0.05, ridge=ridge)
        got = actor(torch.from_numpy(obs).float()).detach().numpy()
        errs[ridge] = np.sqrt(((got - drives) ** 2).mean() / (drives ** 2).mean())
    assert errs[1e-6] < 0.3 < 3.0 < errs[0.0], errs


def test_actor_and_actor_controller_refuse_an_observation_of_the_wrong_size():
    from agents.mlp import ActorController

    actor = C.make_actor(C.CommonConfig())
    with pytest.raises(BadInput, match="200 values per row"):
        actor(torch.zeros(3, 199))
    ctl = ActorController(actor)
    ctl.reset(2)
    with pytest.raises(BadInput, match=r"sensors must have shape \(2, 4\)"):
        ctl.step(np.zeros((2, 3)))
    assert ctl.step(np.zeros((2, 4))).shape == (2, 4)


@pytest.mark.parametrize("obs_scale, action_scale_v", [(10.0, 2.0), (0.37, 1.3)])
def test_the_actor_in_the_loop_computes_its_forward_bit_for_bit(obs_scale, action_scale_v):
    """ActorController's lean step (the layers' own addmm/tanh, the scalings as float32 products in
    numpy) returns exactly actor(obs): scores do not depend on which path ran the network."""
    from agents.mlp import ActorController, ActorMLP

    torch.manual_seed(4)
    actor = ActorMLP(obs_scale=obs_scale, action_scale_v=action_scale_v).eval()
    with torch.no_grad():
        for p in actor.parameters():
            p.normal_(0, 0.3)
    ctl = ActorController(actor)
    g = np.random.default_rng(0)
    for batch in (1, 3, 64):
        ctl.reset(batch)
        for _ in range(60):
            u = ctl.step(g.normal(0, 0.5, (batch, 4)))
            with torch.no_grad():
                want = actor(torch.from_numpy(ctl.observation())).numpy().astype(np.float64)
            assert u.dtype == np.float64 and np.array_equal(u, want)


@pytest.mark.parametrize("agent", ["ddpg", "ppo"])
def test_robust_selection_reaches_the_periodic_evaluation_of_off_and_on_policy_agents(agent, tmp_path):
    """``select_plant`` is scored at every periodic evaluation (PPO ignored it before session 20), and the
    actor kept is the best by the robust score, named in its provenance."""
    res, out, _ = _train(agent, tmp_path, select_plant="perturbed:easy", select_members=2)
    sel = res["final_eval"]["select"]
    assert sel["stable"] in (True, False) and np.isfinite(sel["worst_member_rms_pct"])
    if res["selected"] != "final":
        assert "2 perturbed:easy members" in res["selected"]
        assert C.selection_score(res["best_eval"]) >= C.selection_score(res["final_eval"])
    _, meta = load_actor(C.actor_file_for(out))
    assert meta["provenance"]["selected"] == res["selected"]


def test_robust_selection_scores_the_worst_of_nominal_and_the_selection_members():
    nominal = {"stable": True, "rms_red_pct": [40.0, 41.0, 42.0, 43.0], "worst_psd_pct": 60.0}
    assert C.selection_score(nominal) == 60.0
    members = {"stable": True, "worst_member_psd_pct": 30.0, "worst_member_rms_pct": 12.5}
    assert C.selection_score({**nominal, "select": members}) == 12.5
    assert C.selection_score({**nominal, "select": {**members, "stable": False}}) == -np.inf
    assert C.selection_score({**nominal, "rms_red_pct": [40.0, -1.0, 42.0, 43.0]}) == -np.inf


def test_time_to_tables_is_the_first_evaluation_that_meets_every_cell_of_the_papers_tables_1_and_2():
    from plants.scenarios import PAPER_SIM1_PEAK_RED_PCT, PAPER_SIM1_RMS_RED_PCT

    cells = np.array(PAPER_SIM1_PEAK_RED_PCT)
    exact = {"stable": True, "rms_red_pct": list(PAPER_SIM1_RMS_RED_PCT), "psd_red_pct": cells.tolist()}
    assert C.meets_paper_tables(exact)                                        # the paper's own figures meet it
    one_short = cells.copy()
    one_short[2, 0] -= 0.01                                                   # sensor 3 at 52 Hz: 93.70 < 93.71
    assert not C.meets_paper_tables({**exact, "psd_red_pct": one_short.tolist()})
    assert not C.meets_paper_tables({**exact, "rms_red_pct": [99.0, 45.2, 99.0, 99.0]})   # sensor 2 below 45.21
    assert not C.meets_paper_tables({**exact, "stable": False})
    high = {**exact, "rms_red_pct": [90.0] * 4, "psd_red_pct": (cells + 5).tolist()}
    evals = [(100, {**exact, "psd_red_pct": one_short.tolist()}), (200, high), (300, exact)]
    rows = [{"plant_steps": 100, "wall_s": 1.5, "sim1_worst_psd_pct": 1.0}, {"plant_steps": 150, "wall_s": 2.0},
            {"plant_steps": 200, "wall_s": 3.25, "sim1_worst_psd_pct": 2.0}]
    assert C.time_to_tables(evals, rows) == {"plant_steps": 200, "wall_s": 3.25}
    assert C.time_to_tables(evals[:1], rows) is None


def test_teacher_options_reach_the_cloned_teacher():
    """A teacher told to pay 100x more for effort gives a clone with smaller drives on the same data."""
    from agents.ddpg import DDPGConfig

    def clone_gain(opts):
        cfg = DDPGConfig(bc_teacher="lqg", bc_teacher_options=opts, bc_epochs=0, bc_rows=2, bc_steps=400,
                         bc_probe_v=0.0, threads=1)
        actor = C.make_actor(cfg)
        bc = C.behaviour_clone(actor, cfg, log=lambda m: None)
        assert bc["teacher_options"] == opts
        return bc["rounds"][0]["teacher_rms_v"]

    assert clone_gain({"effort_weight": 10.0}) < 0.5 * clone_gain({})


def test_the_broadband_model_sees_the_24hz_instability_that_fir_hides():
    """The shipped ``ddpg`` (the LQG clone) amplifies the rig emulator by 316-526 % (policies README).
    Its small-signal loop is stable on ``fir`` and unstable on ``fir-broadband``, at 24 Hz."""
    actor, _ = load_actor(POLICY_DIR / "ddpg.pt")
    on_fir = C.linear_loop_radius(actor, plant="fir")
    on_bb = C.linear_loop_radius(actor, plant="fir-broadband")
    assert on_fir["radius"] < 1.0 < on_bb["radius"]
    assert 20.0 < on_bb["frequency_hz"] < 28.0


def test_the_shipped_reinforce_bb_was_selected_inside_the_loop_bound_on_the_broadband_model():
    """``reinforce-bb`` (REINFORCE at 0.03 V, shielded on ``fir`` and ``fir-broadband``, robust selection
    on ``fir-broadband``): its obs = 0 loop is inside 0.9998 on both models, where the suite's three
    0.03 V actors reach 1.0001-1.0041 at 39 Hz on ``fir-broadband``; and it meets the paper's worst
    cells on ``fir``/``sim1`` (10 s)."""
    from bench.evaluate import evaluate

    actor, meta = load_actor(POLICY_DIR / "reinforce-bb.pt")
    cfg = meta["provenance"]["config"]
    assert meta["provenance"]["agent"] == "reinforce" and cfg["select_plant"] == "fir-broadband"
    assert cfg["explore_white_v"] == 0.03 and cfg["select_loop_radius_max"] == 0.9998
    assert cfg["loop_model"] == "fir+fir-broadband" and cfg["loop_radius_max"] == 0.9998
    for model in ("fir", "fir-broadband"):
        assert C.linear_loop_radius(actor, plant=model)["radius"] <= 0.9998, model
    res = evaluate("reinforce-bb", plant="fir", scenario="sim1", seconds=10.0, warmup=2.0).results[0]
    assert min(res["rms"]["reduction_pct"]) > 57.65            # Table 1's largest cell (quoted)
    assert min(p["reduction_pct"] for p in res["psd_peaks"]) > 62.24   # Table 2's worst cell (quoted)


@pytest.mark.parametrize("name", ["ddpg-dr", "td3-dr"])
def test_robust_policies_were_trained_with_domain_randomisation_from_the_robust_teacher(name):
    _, meta = load_actor(POLICY_DIR / f"{name}.pt")
    prov = meta["provenance"]
    assert prov["plant"].startswith("perturbed:") and prov["config"]["select_plant"].startswith("perturbed:")
    assert prov["bc"]["teacher"] == "lqg" and prov["bc"]["teacher_options"]["sensor_noise_v"] > 1e-3


def test_the_loop_linearised_at_visited_observations_uses_the_mean_jacobian_there():
    """linear_loop_radius(obs=X) linearises with mean_i J(x_i): checked against central differences of
    the actor at each x_i; at X = 0 it is the obs = 0 loop; and a tanh actor driven into saturation has
    a smaller gain there than at 0 (why the obs = 0 bound is conservative for it); the shield's
    "zero+visited" keeps the worse of the two radii."""
    from plants.registry import design_model_weights

    torch.manual_seed(1)
    actor = C.make_actor(C.CommonConfig())
    with torch.no_grad():
        for p in actor.parameters():
            p.normal_(0, 0.3)
    w = design_model_weights("fir")
    x = torch.randn(6, 200, dtype=torch.float32) * 0.05
    eps = 1e-3
    fd = np.zeros((4, 200))
    with torch.no_grad():
        for j in range(200):
            e = torch.zeros(200)
            e[j] = eps
            fd[:, j] = ((actor(x + e) - actor(x - e)) / (2 * eps)).mean(0).double().numpy()
    m = C.linear_loop_matrix(fd, w)
    want = float(np.max(np.abs(np.linalg.eigvals(m))))
    got = C.linear_loop_radius(actor, weights=w, obs=x)
    assert got["radius"] == pytest.approx(want, rel=1e-3) and got["gain_norm"] == pytest.approx(np.linalg.norm(fd), rel=1e-3)
    at_zero = C.linear_loop_radius(actor, weights=w)
    assert C.linear_loop_radius(actor, weights=w, obs=torch.zeros(3, 200)) == pytest.approx(at_zero, rel=1e-5)   # float32 kernels: batched vs single
    assert C.linear_loop_radius(actor, weights=w, obs=x * 200)["gain_norm"] < 0.5 * at_zero["gain_norm"]
    from agents.ppo import PPOConfig

    radii = {}
    for where in ("zero", "visited", "zero+visited"):   # the shield's radius: at 0, at the rollout's obs, the worse
        shield = C.StabilityShield(actor, None, PPOConfig(loop_radius_max=0.9, loop_linearise_at=where))
        shield.obs = x * 200
        radii[where] = shield._radius()
    assert radii["zero"] == pytest.approx(at_zero["radius"]) and radii["visited"] < radii["zero"]
    assert radii["zero+visited"] == max(radii["zero"], radii["visited"])


def test_ppo_shield_at_visited_observations_holds_the_bound_and_the_off_policy_agents_refuse_it(tmp_path):
    """loop_linearise_at="visited": PPO's shield linearises at its rollout's observations, so a bound
    below the starting loop still undoes every step; DDPG has no such rollout and says so."""
    from agents.mlp import actor_hash

    _, out, cfg = _train("ppo", tmp_path, select="final", loop_radius_max=0.5, loop_check_every=8,
                         loop_shield="project", loop_linearise_at="visited")
    torch.manual_seed(0)
    start = actor_hash(C.make_actor(cfg))
    held, _ = load_actor(C.actor_file_for(out))
    assert actor_hash(held) == start
    with pytest.raises(BadInput, match="loop_linearise_at"):
        _train("ddpg", tmp_path, loop_radius_max=0.9, loop_linearise_at="visited")
    with pytest.raises(BadInput, match="loop_linearise_at"):
        _train("ppo", tmp_path, loop_radius_max=0.9, loop_linearise_at="mean")


def test_ppo_stability_shield_holds_the_actor_inside_the_bound(tmp_path):
    """PPO with loop_radius_max below its starting loop's radius, checked after each rollout's 8
    updates: every step is undone (project keeps no fraction of it), so the actor file holds the
    initial weights; the same run without the shield moves the actor. The periodic evaluation logs
    the linearised loop (eval_plant fir)."""
    from agents.mlp import actor_hash

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _, out_free, cfg = _train("ppo", tmp_path / "a", select="final")
    _, out_held, _ = _train("ppo", tmp_path / "b", select="final", loop_radius_max=0.5, loop_check_every=8,
                            loop_shield="project")
    torch.manual_seed(0)
    start = actor_hash(C.make_actor(cfg))
    held, _ = load_actor(C.actor_file_for(out_held))
    free, _ = load_actor(C.actor_file_for(out_free))
    assert C.linear_loop_radius(C.make_actor(cfg))["radius"] > 0.5     # the bound is below the start
    assert actor_hash(held) == start and actor_hash(free) != start
    evals = C.load_checkpoint(out_held, "ppo")["extra"]["evals"]
    assert evals and all(0.5 < ev["loop"]["radius"] < 1 for _, ev in evals)


def test_the_cross_row_baseline_removes_what_the_shared_exciter_decides_and_nothing_of_the_row_itself():
    """PPO's cross_row_baseline: within a group the advantage part common to all rows (what the shared
    exciter decides) vanishes exactly; what is left for row i is its own part minus the mean of its
    group-mates', so row i's baseline does not depend on row i (d out_i / d adv_i = 1): unbiased."""
    from agents.ppo import cross_row_advantage

    g = torch.Generator().manual_seed(0)
    common = torch.randn(2, 1, 30, 1, generator=g) * 100          # 2 groups, per step
    own = torch.randn(2, 4, 30, 1, generator=g)
    adv = (common + own).reshape(8, 30, 1).requires_grad_(True)
    out = cross_row_advantage(adv, groups=2)
    mates = (own.sum(1, keepdim=True) - own) / 3
    assert torch.allclose(out, (own - mates).reshape(8, 30, 1), atol=1e-4)
    jac = torch.autograd.grad(out[5, 7, 0], adv)[0]
    assert jac[4:8, 7, 0].tolist() == pytest.approx([-1 / 3, 1.0, -1 / 3, -1 / 3])
    assert torch.count_nonzero(jac) == 4                           # the step's own group only


def test_ppo_trains_with_common_random_numbers_and_refuses_the_baseline_without_groups(tmp_path):
    res, _, _ = _train("ppo", tmp_path, exciter_groups=2, cross_row_baseline=True)
    assert res["plant_steps"] >= 800
    for groups in (0, 8):    # 8 rows: no groups, or groups of one row
        with pytest.raises(BadInput, match="cross_row_baseline"):
            _train("ppo", tmp_path, exciter_groups=groups, cross_row_baseline=True)


def test_the_cross_row_reward_cancels_the_exciters_energy_and_keeps_what_a_drive_changed(tmp_path):
    """Off-policy cross_row_reward (common random numbers for the critic): rows of a group share the
    exciter, so with equal drives their stored rewards are exactly 0, and a row that drives differently
    keeps its own reward change. Over 50 steps (a secondary path's length) the exciter's energy is most
    of the raw return's variance: without it the variance falls more than five-fold at 0.1 V drives."""
    from plants.envs import make_env

    env = make_env("fir", batch_size=6, scenario="noise", seed=3, max_steps=10**6, exciter_groups=2)
    td = env.reset()
    g = torch.Generator().manual_seed(0)
    raw, stored = [], []
    for _ in range(1200):
        u = torch.zeros(6, 4)
        u[1] = 0.1 * torch.randn(4, generator=g)                  # only row 1 (group 0) drives
        td.set("action", u)
        td = env.step(td)
        r = td.get(("next", "reward"))
        raw.append(r)
        stored.append(C.leave_one_out(r, 2))
        td = td.get("next")
    raw, stored = torch.stack(raw)[100:], torch.stack(stored)[100:]   # (T, 6, 1) after the start-up
    assert float(stored[:, 3:].abs().max()) <= 1e-6 * float(raw.abs().max())   # group 1: equal drives
    assert torch.allclose(stored[:, 1], raw[:, 1] - raw[:, 0], atol=1e-6)  # rows 0 and 2 alike
    assert torch.count_nonzero(raw[:, 1] - raw[:, 0]) > 0
    returns = [x[:, 1, 0].unfold(0, 50, 1).sum(-1) for x in (raw, stored)]
    assert float(returns[1].var()) < 0.2 * float(returns[0].var())
    res, _, _ = _train("ddpg", tmp_path, exciter_groups=2, cross_row_reward=True)
    assert res["plant_steps"] >= 800
    for groups in (0, 8):
        with pytest.raises(BadInput, match="cross_row_reward"):
            _train("ddpg", tmp_path, exciter_groups=groups, cross_row_reward=True)


def test_ddpg_actor_every_holds_the_actor_between_its_steps(tmp_path):
    """actor_every k: the actor steps at every k-th critic step only; with k beyond the run's updates it
    never moves while the critic learns; k < 1 is refused."""
    from agents.mlp import actor_hash

    res, out, cfg = _train("ddpg", tmp_path, select="final", actor_every=10 ** 6)
    actor, _ = load_actor(C.actor_file_for(out))
    torch.manual_seed(0)
    assert res["updates"] > cfg.critic_warmup_updates and actor_hash(actor) == actor_hash(C.make_actor(cfg))
    crit = [r["loss_critic"] for r in C.Curve(C.load_checkpoint(out, "ddpg")["extra"]["curve"]).rows
            if r["loss_critic"] != ""]
    assert len(set(np.round(crit, 9))) > 1
    (tmp_path / "k2").mkdir()
    _, out2, _ = _train("ddpg", tmp_path / "k2", select="final", actor_every=2)
    assert actor_hash(load_actor(C.actor_file_for(out2))[0]) != actor_hash(C.make_actor(cfg))
    with pytest.raises(BadInput, match="actor_every must be >= 1"):
        _train("ddpg", tmp_path, actor_every=0)


@pytest.mark.parametrize("agent", ["ddpg", "td3", "sac", "ppo"])
@pytest.mark.parametrize("over", [{}, {"actor_trainable": "last"}, {"actor_bias": True}])
def test_every_parameter_that_takes_a_gradient_is_one_an_optimizer_moves(agent, over):
    """No optimizer zeroes the gradient of a parameter it does not own, so such a gradient would sum
    over every update and a gradient-norm clip would spend its budget on it (the actor's frozen
    biases did, before session 23). The frozen parameters take none."""
    import importlib

    mod_name, cls = AGENT_CONFIGS[agent]
    mod = importlib.import_module(mod_name)
    parts = mod.make_agent(getattr(mod, cls)(threads=1, **over))
    owned = {id(p) for k, o in parts.items() if k.startswith("opt") for g in o.param_groups for p in g["params"]}
    taking = [n for n, p in parts["loss"].named_parameters() if p.requires_grad and id(p) not in owned]
    assert taking == []
    actor_weights = [n for n, p in parts["actor"].named_parameters() if id(p) in owned]
    expect = 4 if not over else (1 if "actor_trainable" in over else 8)   # 4 layers: weights (and biases)
    assert len(actor_weights) == expect, actor_weights


def test_the_actors_clip_measures_only_the_gradient_of_what_trains():
    """Two DDPG actor updates: the second clip's norm is that update's gradient of the trained weights
    alone, not a sum carried over from the first in the untrained biases."""
    from tensordict import TensorDict

    from agents import ddpg

    torch.manual_seed(0)
    parts = ddpg.make_agent(ddpg.DDPGConfig(threads=1))
    actor, loss = parts["actor"], parts["loss"]
    g = torch.Generator().manual_seed(1)

    def batch():
        return TensorDict({"observation": 0.1 * torch.randn(64, 200, generator=g),
                           "action": 0.1 * torch.randn(64, 4, generator=g),
                           ("next", "observation"): 0.1 * torch.randn(64, 200, generator=g),
                           ("next", "reward"): torch.randn(64, 1, generator=g),
                           ("next", "done"): torch.zeros(64, 1, dtype=torch.bool),
                           ("next", "terminated"): torch.zeros(64, 1, dtype=torch.bool)}, [64])

    for _ in range(2):
        parts["opt_actor"].zero_grad()
        loss(batch())["loss_actor"].backward()
        fresh = torch.sqrt(sum(p.grad.pow(2).sum() for p in parts["opt_actor"].param_groups[0]["params"]))
        total = torch.nn.utils.clip_grad_norm_(actor.parameters(), 1e9)
        assert float(total) == pytest.approx(float(fresh), rel=1e-6)


AGENT_CONFIGS = {"ddpg": ("agents.ddpg", "DDPGConfig"), "td3": ("agents.td3", "TD3Config"),
                 "sac": ("agents.sac", "SACConfig"), "ppo": ("agents.ppo", "PPOConfig"),
                 "reinforce": ("agents.reinforce", "ReinforceConfig")}


def _config(agent, **kw):
    import importlib

    mod_name, cls = AGENT_CONFIGS[agent]
    mod = importlib.import_module(mod_name)
    return mod, getattr(mod, cls)(**kw)


@pytest.mark.parametrize("agent", list(AGENT_CONFIGS))
@pytest.mark.parametrize("setting, message", [
    (dict(gamma=2.0), r"gamma must be in \(0, 1\], got 2.0"),
    (dict(gamma="abc"), "gamma must be a number, got 'abc'"),
    (dict(gamma=float("nan")), "gamma must be a number"),
    (dict(num_envs=0), "num_envs must be >= 1, got 0"),
    (dict(threads=0), "threads must be >= 1"),
    (dict(hidden=(200, 0)), "hidden must be a non-empty list of layer widths"),
    (dict(hidden=()), "hidden must be a non-empty list"),
    (dict(hidden=(200, 1_000_000)), r"hidden must be a non-empty list of layer widths in 1..8,192"),
    (dict(num_envs=100_000_000), "num_envs must be at most 16,384, got 100000000"),
    (dict(reward_scale=-1.0), "reward_scale must be 'auto' or a number > 0"),
    (dict(exciter_groups=3), "exciter_groups must be 0 or a divisor of num_envs 64, got 3"),
    (dict(select="best"), "select must be one of 'final', 'sim1-worst-psd'"),
    (dict(eval_plant="nosuch"), "unknown plant 'nosuch'"),
    (dict(actor_bias=1), "actor_bias must be true or false, got 1"),
    (dict(select_loop_radius_max=0.999), "select_loop_radius_max needs select_plant"),
    (dict(select_loop_radius_max=0.999, select_plant="perturbed:easy"), "is a family of plants, not one model"),
    (dict(select_loop_radius_max=0.999, select_plant="rig"), "is not a linear model"),
])
def test_every_agent_refuses_a_setting_of_the_wrong_type_or_range_naming_it(agent, setting, message):
    mod, cfg = _config(agent, **setting)
    with pytest.raises(BadInput, match=message):
        mod.check_config(cfg)


@pytest.mark.parametrize("agent, setting, message", [
    ("ddpg", dict(tau=0.0), r"tau must be in \(0, 1\]"), ("ddpg", dict(batch_size=0), "batch_size must be >= 1"),
    ("ddpg", dict(n_step=0), "n_step must be >= 1"), ("ddpg", dict(buffer_size=0), "buffer_size must be >= 1"),
    ("ddpg", dict(buffer_size=10**9), "buffer_size must be at most 10,000,000"),
    ("ddpg", dict(loop_model="fir+"), "loop_model must be model names joined by '\\+', got 'fir\\+'"),
    ("ddpg", dict(lr_actor=-1e-5), "lr_actor must be >= 0"), ("ddpg", dict(loss_function="huber"), "loss_function"),
    ("ddpg", dict(explore_band_hz=(60.0, 50.0)), "explore_band_hz must be"),
    ("ddpg", dict(loop_radius_max=1.5), r"loop_radius_max must be in \[0, 1\]"),
    ("td3", dict(policy_delay=0), "policy_delay must be >= 1"), ("sac", dict(alpha_init=0.0), "alpha_init must be > 0"),
    ("ppo", dict(gae_lambda=1.5), r"gae_lambda must be in \[0, 1\]"), ("ppo", dict(epochs=0), "epochs must be >= 1"),
    ("ppo", dict(clip_epsilon=0.0), "clip_epsilon must be > 0"),
    ("reinforce", dict(lr_end_fraction=2.0), "lr_end_fraction must be in"),
])
def test_agent_specific_settings_out_of_range_are_refused(agent, setting, message):
    mod, cfg = _config(agent, **setting)
    with pytest.raises(BadInput, match=message):
        mod.check_config(cfg)


def test_the_defaults_and_every_suite_arms_settings_pass_the_checks():
    """The checks refuse nothing that the agents' defaults or the shipped suites train with."""
    import yaml

    n = 0
    for suite in sorted((ROOT / "bench" / "suites").glob("*.yaml")):
        for name, spec in (yaml.safe_load(suite.read_text()).get("define") or {}).items():
            train = spec.get("train") if isinstance(spec, dict) else None
            if train:
                mod, default = _config(train["agent"])
                cls = type(default)
                mod.check_config(C.config_from_dict(cls, {**(train.get("set") or {}), "plant": train["plant"]}))
                n += 1
    for agent in AGENT_CONFIGS:
        mod, cfg = _config(agent)
        mod.check_config(cfg)
    assert n >= 20, n


def test_train_command_refuses_a_bad_setting_before_it_starts_and_writes_nothing(tmp_path):
    p = subprocess.run([sys.executable, "-m", "bench.cli", "train", "ddpg", "--set", "gamma=2", "--steps", "100",
                        "--out", str(tmp_path / "x.ckpt")], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == ["avcbench: error: gamma must be in (0, 1], got 2"]
    assert list(tmp_path.iterdir()) == []


def test_sac_refuses_the_exploration_settings_it_would_ignore(tmp_path):
    with pytest.raises(BadInput, match="explore_white_v do\\(es\\) not apply"):
        _train("sac", tmp_path, explore_white_v=0.1)


def test_the_pole_count_by_the_argument_principle_is_the_loop_matrix_eigenvalue_count():
    """``LoopPoleCount`` (the shield's check) against the oracle, the eigenvalues of
    ``linear_loop_matrix``: shipped actors' Jacobians at gains 0.5-2 and random ones, on ``fir`` and on
    a 150-tap cut of ``fir-broadband``, at radii 1e-4 either side of the dominant pole and at fixed
    ones; every count agrees, from 0 up to hundreds of poles. ``loop_radius_by_count`` finds the
    dominant pole's radius to 1e-6 and its frequency to 0.02 Hz."""
    from agents.mlp import load_actor
    from plants.registry import design_model_weights

    rng = np.random.default_rng(0)
    jacs = [C.actor_jacobian(load_actor(f"agents/policies/{name}.pt")[0]) * gain
            for name in ("ddpg", "reinforce-bb") for gain in (0.5, 1.0, 1.4, 2.0)]
    jacs += [rng.normal(0, 0.05, (4, 200)), rng.normal(0, 0.3, (4, 200))]
    n_checked, counts = 0, set()
    for w in (design_model_weights("fir"), design_model_weights("fir-broadband")[:, :, :150]):
        for jac in jacs:
            ev = np.linalg.eigvals(C.linear_loop_matrix(jac, w))
            mod = np.abs(ev)
            top = float(mod.max())
            for radius in (top - 1e-4, top + 1e-4, 0.95, 0.9998, 1.0, 1.05):
                if not 0.9 <= radius <= 1.5:
                    continue
                want = int(np.sum(mod > radius))
                assert C.LoopPoleCount(w, radius).count(jac) == want, (w.shape, radius, top)
                n_checked += 1
                counts.add(want)
            if 0.9 < top < 1.5:
                f_hz = abs(np.angle(ev[np.argmax(np.abs(ev))])) * 1000 / (2 * np.pi)
                got = C.loop_radius_by_count(jac, w)
                assert got["radius"] == pytest.approx(top, abs=2e-6)
                assert got["frequency_hz"] == pytest.approx(f_hz, abs=0.02)
    assert n_checked > 100 and 0 in counts and max(counts) > 100


def test_loop_restore_moves_an_unstable_actor_inside_the_radius_and_leaves_a_stable_one_alone():
    """LoopRestore: gradient steps on the poles' excess take an actor whose small-signal loop on fir is
    unstable (radius ~1.03) back inside 0.999, as linear_loop_radius then measures; the penalty's
    gradient agrees with finite differences; an actor already inside is not touched."""
    from agents.mlp import actor_hash
    from plants.registry import design_model_weights

    w = design_model_weights("fir")
    torch.manual_seed(0)
    actor = C.make_actor(C.CommonConfig())
    with torch.no_grad():
        actor.net[-1].weight.mul_(200)
    r = C.LoopRestore("fir", 0.999, weights=w, max_steps=30)
    before = C.linear_loop_radius(actor, weights=w)["radius"]
    pen, top, g = r.penalty(actor, grad=True)
    assert before > 1.01 and top == pytest.approx(before, rel=1e-9) and pen > 0
    p = actor.net[-1].weight
    d = torch.zeros_like(p)
    d[1, 3] = 1e-4
    with torch.no_grad():
        p += d
        up = r.penalty(actor)[0]
        p -= 2 * d
        down = r.penalty(actor)[0]
        p += d
    assert float(g[p][1, 3]) == pytest.approx((up - down) / 2e-4, rel=0.05)
    first, last = r.restore(actor)
    assert first == pytest.approx(before, rel=1e-9)
    assert last <= 0.999 + 1e-9 and C.linear_loop_radius(actor, weights=w)["radius"] == pytest.approx(last, rel=1e-9)
    torch.manual_seed(0)
    calm = C.make_actor(C.CommonConfig())
    h = actor_hash(calm)
    assert r.restore(calm)[0] < 0.999 and actor_hash(calm) == h
    with pytest.raises(BadInput, match="loop_restore_radius"):
        C.LoopRestore("fir", 1.0)


def test_the_tangent_shield_keeps_the_part_of_a_step_that_does_not_push_the_loop_out():
    """loop_shield="tangent": a step that takes the loop past the bound loses its component along the
    gradient of the poles' excess. A step made of an outward part plus a part orthogonal to it ends
    inside the bound and keeps more of the orthogonal part than "project", which can only shorten both."""
    from agents.ppo import PPOConfig

    torch.manual_seed(0)
    actor = C.make_actor(C.CommonConfig())
    with torch.no_grad():
        actor.net[-1].weight.mul_(10)
    r0 = C.linear_loop_radius(actor)["radius"]
    assert r0 < 0.99
    bound = r0 + 0.002
    wp = actor.net[-1].weight
    w = wp.detach()
    _, _, grad = C.LoopRestore("fir", r0 - 0.01).penalty(actor, grad=True)
    out = grad[wp] / grad[wp].norm()
    side = torch.randn(w.shape, generator=torch.Generator().manual_seed(1))
    side -= (side * out).sum() * out
    side /= side.norm()
    kept = {}
    for mode in ("tangent", "tangent-each", "project"):
        a = C.make_actor(C.CommonConfig())
        a.load_state_dict(actor.state_dict())
        shield = C.StabilityShield(a, None, PPOConfig(loop_radius_max=bound, loop_shield=mode), log=lambda m: None)
        with torch.no_grad():
            a.net[-1].weight += 0.05 * w.norm() * (out + side)
        assert C.linear_loop_radius(a)["radius"] > bound
        shield.enforce(1)
        assert C.linear_loop_radius(a)["radius"] <= bound + 1e-12
        # the tangent projections bring this step inside on their own; "project" keeps a fraction
        want = {"tangent": 1} if mode.startswith("tangent") else {"part": 1}
        assert shield.summary() == {"across": 1, **{k: want.get(k, 0) for k in ("tangent", "part", "none", "rollback")}}
        moved = a.net[-1].weight.detach() - w
        kept[mode] = float((moved * side).sum() / (0.05 * w.norm()))
        assert torch.count_nonzero(a.net[0].bias) == 0
    assert kept["tangent"] > 0.9 and kept["tangent"] > kept["project"] + 0.3, kept
    assert kept["tangent-each"] > 0.9, kept


def test_each_pole_gradient_is_the_derivative_of_that_poles_modulus():
    """LoopRestore.pole_gradients (the "tangent-each" shield): one gradient per pole above the radius,
    each the first-order change of the largest pole's modulus along it (finite differences)."""
    torch.manual_seed(0)
    actor = C.make_actor(C.CommonConfig())
    with torch.no_grad():
        actor.net[-1].weight.mul_(10)
    r0 = C.linear_loop_radius(actor)["radius"]
    grads = C.LoopRestore("fir", r0 - 1e-6).pole_gradients(actor)
    assert len(grads) == 1                    # the largest pole (a complex pair counted once)
    wp = actor.net[-1].weight
    g = grads[0][wp]
    eps = 1e-4 / float(g.norm())
    with torch.no_grad():
        wp += eps * g
    r1 = C.linear_loop_radius(actor)["radius"]
    assert r1 - r0 == pytest.approx(eps * float(g.pow(2).sum()), rel=0.05)


@pytest.mark.parametrize("agent", ["ddpg", "ppo", "reinforce"])
def test_train_rerun_records_the_learning_curve_and_the_evaluations(agent, tmp_path):
    """``avcbench train --rerun FILE``: the curve's mean reward and every periodic evaluation's worst
    PSD-peak reduction as rerun scalars on the plant_steps timeline, the same numbers as the curve's
    rows; the file appears complete (no temporary left beside it)."""
    import importlib

    from rerun.chunk import RrdReader

    mod = importlib.import_module(f"agents.{agent}")
    if agent == "reinforce":
        cfg = mod.ReinforceConfig(**{**TINY, "total_steps": 1920, "window_steps": 20, "horizon": 30,
                                     "episode_steps": 500, "curve_every_steps": 320})
    else:
        cls = {"ddpg": "DDPGConfig", "ppo": "PPOConfig"}[agent]
        extra = dict(rollout_steps=20, minibatch=40, epochs=2) if agent == "ppo" else OFF
        cfg = getattr(mod, cls)(**{**TINY, **extra})
    rrd = tmp_path / "curve.rrd"
    mod.train(cfg, tmp_path / "run.ckpt", progress=False, rerun=str(rrd))
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
    chunks = list(RrdReader(rrd).stream())

    def values(entity):
        cols = [c.to_record_batch().column("Scalars:scalars") for c in chunks if c.entity_path == entity]
        return np.concatenate([np.asarray(col.flatten(), dtype=float) for col in cols]) if cols else np.array([])

    rows = C.Curve(C.load_checkpoint(tmp_path / "run.ckpt", agent)["extra"]["curve"]).rows
    reward = [r["mean_reward_scaled"] for r in rows if r["mean_reward_scaled"] != ""]
    worst = [r["sim1_worst_psd_pct"] for r in rows if r["sim1_worst_psd_pct"] != ""]
    assert len(reward) >= 2 and len(worst) >= 1
    np.testing.assert_allclose(values("/train/mean_reward_scaled"), reward, rtol=1e-6)
    np.testing.assert_allclose(values("/eval/sim1_worst_psd_pct"), worst, rtol=1e-6)


def test_ctrl_c_during_training_leaves_the_last_complete_checkpoint_and_no_temporary_file(tmp_path):
    """Ctrl-C (SIGINT) in the middle of ``avcbench train``: the command stops with one line, the last
    checkpoint written loads, and no half-written temporary file is left beside it (every write is a
    temporary file renamed into place)."""
    import signal
    import time

    out = tmp_path / "run.ckpt"
    proc = subprocess.Popen(
        [sys.executable, "-m", "bench.cli", "train", "ddpg", "--plant", "fir", "--steps", "100000000", "--quiet",
         "--set", "threads=1", "--set", "num_envs=8", "--set", "checkpoint_every_s=0", "--set", "learning_starts=160",
         "--set", "batch_size=32", "--set", "eval_every_steps=100000000", "--set", "critic_warmup_updates=10",
         "--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # a runner started in the background ignores SIGINT, and a child inherits that: give it Ctrl-C
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 240
        while not out.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert out.exists() and proc.poll() is None, "no checkpoint before the deadline"
        time.sleep(1.0)                        # checkpoints keep being written: interrupt among them
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1 and err.strip().splitlines()[-1] == "avcbench: aborted", err
    ck = C.load_checkpoint(out, "ddpg")
    assert ck["extra"]["steps"] > 0
    load_actor(C.actor_file_for(out))
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_an_error_raised_while_a_ctrl_c_is_handled_still_reads_as_aborted():
    """A library's handler can replace the KeyboardInterrupt (TorchRL's value estimator raised a
    RuntimeError from inside its except when Ctrl-C landed there): the CLI still says aborted."""
    from bench.cli import _raised_by_an_interrupt

    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise RuntimeError("Converting a tensordict to boolean value is not permitted")  # noqa: B904
    except RuntimeError as exc:
        assert _raised_by_an_interrupt(exc)
    assert not _raised_by_an_interrupt(RuntimeError("a plain failure"))
