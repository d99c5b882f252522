"""The batched TorchRL environment (plants/envs.py)."""
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from plants.envs import OBS_DIM, make_env
from plants.errors import BadInput

torch.set_num_threads(1)


def _rollout(env, n, seed_actions=0):
    g = torch.Generator().manual_seed(seed_actions)
    td = env.reset()
    obs = []
    for _ in range(n):
        td["action"] = (torch.rand(env.batch_size[0], 4, generator=g) - 0.5) * 0.4
        out, td = env.step_and_maybe_reset(td)
        obs.append(out["next", "observation"].clone())
    return torch.stack(obs)


@pytest.mark.parametrize("plant", ["fir", "ode", "rig", "perturbed:medium", "perturbed:hard:3"])
def test_check_env_specs_passes_for_every_plant_kind(plant):
    env = make_env(plant, batch_size=3, max_steps=8)
    check_env_specs(env)
    assert env.observation_spec["observation"].shape[-1] == OBS_DIM == 200


@pytest.mark.parametrize("batch", [2, 2100])  # 2100: the plant's compiled kernel and blocked history
def test_fir_env_equals_the_numpy_plant_from_a_steady_state_start(batch):
    """The episode starts with the exciter already running (past N+50 samples), actuators off; then
    each step equals the numpy FIR plant, and reward = -(sum of squared sensors). Rows 0 and B-1 are
    checked against a separate 2-row plant (BLAS path)."""
    from plants.fir import load_fir_plant

    env = make_env("fir", batch_size=batch, scenario="sim1", seed=1, dtype=torch.float64)
    seen, past = [], []
    orig_next, orig_reset = env._exc.next, env._exc.reset
    env._exc.next = lambda: seen.append(orig_next().copy()) or seen[-1]
    env._exc.reset = lambda *a, **k: past.append(orig_reset(*a, **k)) or past[-1]
    td = env.reset()
    rows = [0, batch - 1]
    plant = load_fir_plant(batch_size=2)
    drive = np.zeros((2, past[-1].shape[1], 5))
    drive[:, :, 0] = past[-1][rows]
    y_past = plant.simulate(drive)  # continues the state like stepping would
    np.testing.assert_allclose(td["observation"].numpy()[rows], y_past[:, ::-1][:, :50].reshape(2, 200), atol=1e-10)
    g = torch.Generator().manual_seed(0)
    for _ in range(80):
        td["action"] = torch.randn(batch, 4, generator=g, dtype=torch.float64) * 0.3
        out = env.step(td)
        y = plant.step(np.concatenate([seen[-1][rows, None], td["action"].numpy()[rows]], 1))
        np.testing.assert_allclose(out["next", "observation"][rows, :4].numpy(), y, atol=1e-10)
        np.testing.assert_allclose(out["next", "reward"].numpy()[rows, 0], -(y**2).sum(1), atol=1e-10)
        td = out["next"].clone()


def test_observation_is_newest_first_time_major():
    env = make_env("fir", batch_size=1, scenario="sim1")
    o = _rollout(env, 3)
    assert torch.equal(o[2][0, 4:8], o[1][0, 0:4])  # lag 1 of step 3 = lag 0 of step 2
    assert torch.equal(o[2][0, 8:12], o[0][0, 0:4])
    assert torch.equal(o[2][0, 12:], o[1][0, 8:196])


def test_ode_and_rig_episodes_start_from_rest():
    for plant in ("ode", "rig"):
        assert torch.all(make_env(plant, batch_size=2).reset()["observation"] == 0)


def test_same_seed_same_rollout_other_seed_different():
    a = _rollout(make_env("fir", batch_size=2, scenario="noise", seed=5), 50)
    b = _rollout(make_env("fir", batch_size=2, scenario="noise", seed=5), 50)
    c = _rollout(make_env("fir", batch_size=2, scenario="noise", seed=6), 50)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_partial_reset_resets_only_the_flagged_rows():
    env = make_env("fir", batch_size=3, scenario="noise", seed=0)
    td = env.reset()
    for _ in range(20):
        td["action"] = torch.zeros(3, 4)
        td = env.step(td)["next"].clone()
    before = td["observation"].clone()
    reset_td = td.clone()
    reset_td["_reset"] = torch.tensor([[False], [True], [False]])
    after = env.reset(reset_td)
    assert int(after["step_count"][1]) == 0 and int(after["step_count"][0]) == 20
    assert not torch.equal(after["observation"][1], before[1])
    assert torch.equal(after["observation"][0], before[0]) and torch.equal(after["observation"][2], before[2])


def test_episodes_truncate_at_max_steps_and_restart():
    env = make_env("fir", batch_size=2, max_steps=5)
    td = env.reset()
    dones = []
    for _ in range(7):
        td["action"] = torch.zeros(2, 4)
        out, td = env.step_and_maybe_reset(td)
        dones.append(bool(out["next", "truncated"].all()))
        assert not out["next", "terminated"].any()
    assert dones == [False, False, False, False, True, False, False]


def test_nan_action_is_refused_and_leaves_the_state_alone():
    env = make_env("fir", batch_size=2)
    td = env.reset()
    td["action"] = torch.zeros(2, 4)
    td = env.step(td)["next"].clone()
    obs = td["observation"].clone()
    td["action"] = torch.tensor([[0.0, 0, 0, 0], [float("nan"), 0, 0, 0]])
    with pytest.raises(BadInput, match="NaN"):
        env.step(td)
    assert torch.equal(torch.from_numpy(env._s.obs), obs)


def test_a_partial_reset_leaves_the_observations_already_handed_out_unchanged():
    env = make_env("fir", batch_size=3, seed=1)
    td = env.reset()
    td["action"] = torch.zeros(3, 4)
    for _ in range(5):
        td = env.step(td)["next"]
        td["action"] = torch.zeros(3, 4)
    last = td["observation"]
    kept = last.clone()
    env.reset(TensorDict({"_reset": torch.tensor([[False], [True], [False]])}, batch_size=[3]))
    assert torch.equal(last, kept)  # the terminal observation a replay buffer holds must not change


def test_perturbed_tier_draws_a_member_per_row_and_redraws_at_reset():
    env = make_env("perturbed:medium", batch_size=2, seed=0)
    w0 = env._fir.weights.copy()  # (2, 4, 5, N): the members the rows are stepped with
    assert w0.shape[0] == 2 and not np.allclose(w0[0], w0[1])
    env.reset()
    assert not np.allclose(env._fir.weights, w0)


def test_unknown_option_and_bad_names_are_bad_input():
    with pytest.raises(BadInput, match="unknown option"):
        make_env("fir", episode_len=3)
    with pytest.raises(BadInput):
        make_env("nonsense")
    with pytest.raises(BadInput):
        make_env("fir", scenario="tones:52,abc")


def test_random_tones_stay_in_band():
    env = make_env("fir", batch_size=4, scenario="noise", random_tones=2)
    f = env.exciter_info()["freqs_hz"]
    assert f.shape == (4, 2) and np.all((f >= 50) & (f <= 60))


@pytest.mark.parametrize("plant", ["fir", "ode"])
def test_ring_observations_are_the_shifted_window_and_never_change_once_handed_out(plant):
    """The observation is a window into a ring buffer (plants.envs.RING_SLACK steps per buffer). Over
    several buffer changes and a partial reset, every observation kept *without* a copy still equals
    the previous one shifted by one sample, with the step's sensors (whose reward it carries) at lag 0."""
    from plants.envs import RING_SLACK

    env = make_env(plant, batch_size=3, scenario="noise", seed=2)
    td = env.reset()
    g = torch.Generator().manual_seed(1)
    kept, rewards, reset_at = [td["observation"]], [], 2 * RING_SLACK + 7
    for n in range(1, 2 * RING_SLACK + 40):
        if n == reset_at:
            r = td.clone()
            r["_reset"] = torch.tensor([[False], [True], [False]])
            td = env.reset(r)
            kept[-1] = td["observation"]
        td["action"] = (torch.rand(3, 4, generator=g) - 0.5) * 0.4
        out = env.step(td)
        kept.append(out["next", "observation"])
        rewards.append(out["next", "reward"])
        td = out["next"]
    for n in range(1, len(kept)):
        rows = [0, 2] if n == reset_at - 1 else [0, 1, 2]  # kept[reset_at - 1]: row 1 after its reset
        assert torch.equal(kept[n][rows, 4:], kept[n - 1][rows, :-4]), n
        torch.testing.assert_close(rewards[n - 1][rows, 0], -(kept[n][rows, :4].double() ** 2).sum(1).float())
    assert torch.equal(kept[reset_at][1, 4:], kept[reset_at - 1][1, :-4])  # row 1 went on from its reset
    assert not torch.equal(kept[reset_at - 1][1, 4:], kept[reset_at - 2][1, :-4])  # ... which was afresh


def test_rollout_without_copies_equals_a_rollout_cloned_at_every_step():
    """EnvBase.rollout keeps shallow copies of each step and stacks them at the end: no later step may
    have written into an observation handed out earlier."""
    from plants.envs import RING_SLACK

    n, max_steps = 2 * RING_SLACK + 20, RING_SLACK + 50
    actions = torch.zeros(n, 2, 4).uniform_(-0.2, 0.2, generator=torch.Generator().manual_seed(0))
    ro = make_env("fir", batch_size=2, seed=4, max_steps=max_steps).rollout(n, actions=list(actions),
                                                                            break_when_any_done=False)
    env = make_env("fir", batch_size=2, seed=4, max_steps=max_steps)
    td, obs = env.reset(), []
    for a in actions:
        td["action"] = a
        out, td = env.step_and_maybe_reset(td)
        obs.append(out["next", "observation"].clone())
    assert torch.equal(ro["next", "observation"], torch.stack(obs, 1))
    assert ro["next", "truncated"][:, max_steps - 1].all() and not ro["next", "truncated"][:, max_steps - 2].any()


def test_step_output_needs_no_post_processing():
    """The env skips EnvBase._step_proc_data (reward reshape, completion of missing done keys): on its
    step output that pass changes nothing, and with run_type_checks on it still runs and passes."""
    from torchrl.envs import EnvBase

    env = make_env("fir", batch_size=3, max_steps=2)
    td = env.reset()
    for _ in range(2):
        td["action"] = torch.zeros(3, 4)
        out = env._step(td)
        ref = EnvBase._step_proc_data(env, out.clone())
        assert set(ref.keys()) == set(out.keys())
        for k in ref.keys():
            assert ref[k].shape == out[k].shape and ref[k].dtype == out[k].dtype and torch.equal(ref[k], out[k])
        td = env.step(td)["next"]
    env.run_type_checks = True
    td["action"] = torch.zeros(3, 4)
    env.step(td)


def test_any_done_shortcut_agrees_with_envbase():
    from torchrl.envs import EnvBase

    env = make_env("fir", batch_size=3, max_steps=3)
    td = env.reset()
    seen = []
    for _ in range(4):
        td["action"] = torch.zeros(3, 4)
        out = env.step(td)
        nxt = out["next"]
        for variant in ("as returned", "torch in place", "numpy in place"):
            probe = nxt.copy()  # shallow: the same done tensor
            if variant == "torch in place":
                probe["done"][1] = True
            elif variant == "numpy in place":
                probe["done"].numpy()[2] = True
            expect = EnvBase.any_done(env, probe.clone())
            assert bool(env.any_done(probe)) == bool(expect), variant
            seen.append(bool(expect))
        td = nxt.clone()  # carry on past max_steps without a reset: done stays True from step 3 on
    assert True in seen and False in seen


@pytest.mark.parametrize("batch", [1, 5, 64])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_every_non_finite_action_is_refused(batch, bad):
    env = make_env("fir", batch_size=batch)
    td = env.reset()
    for row, col in [(0, 0), (batch - 1, 3), (batch // 2, 2)]:
        td["action"] = torch.zeros(batch, 4)
        td["action"][row, col] = bad
        with pytest.raises(BadInput, match=f"row {row}"):
            env.step(td)


def test_huge_finite_actions_are_clipped_not_refused():
    env = make_env("fir", batch_size=2)
    td = env.reset()
    td["action"] = torch.tensor([[3e38, -3e38, 0, 0], [5.0, 0, 0, 0]])
    env.step(td)
    td = env.reset()
    td["action"] = torch.tensor([[1e300, 0, 0, 0], [0, 0, 0, -1e300]], dtype=torch.float64)
    env.step(td)
    assert np.array_equal(env._drive_t[1:, 0], [2, 0, 0, 0]) and np.array_equal(env._drive_t[1:, 1], [0, 0, 0, -2])



def test_exciter_made_in_row_blocks_equals_all_rows_at_once(monkeypatch):
    """The exciter buffer is generated in blocks of _GEN_ROWS rows (cache-sized temporaries); the
    generator fills row by row, so the signal is the same as one block over every row."""
    import plants.envs as envs

    def first_steps(gen_rows):
        monkeypatch.setattr(envs, "_GEN_ROWS", gen_rows)
        env = make_env("fir", batch_size=150, scenario="noise", seed=3, random_tones=1)
        td, xs = env.reset(), []
        for _ in range(envs._CHUNK + 5):  # past one refill
            xs.append(env._exc.next().copy())
        return np.stack(xs), td["observation"]

    assert envs._GEN_ROWS < 150
    (x_blk, o_blk), (x_all, o_all) = first_steps(envs._GEN_ROWS), first_steps(10_000)
    assert np.array_equal(x_blk, x_all) and torch.equal(o_blk, o_all)


def test_sensor_noise_is_measurement_noise_seen_and_rewarded_but_not_in_the_plant():
    """With zero drives the plant's vibration is the same with and without measurement noise; the
    agent sees vibration + white noise of the requested RMS, and is rewarded on what it sees."""
    quiet = make_env("fir", batch_size=64, scenario="noise", seed=3, dtype=torch.float64)
    noisy = make_env("fir", batch_size=64, scenario="noise", seed=3, dtype=torch.float64, sensor_noise_v=0.01)
    tq, tn = quiet.reset(), noisy.reset()
    diffs = []
    for _ in range(300):
        tq["action"] = tn["action"] = torch.zeros(64, 4, dtype=torch.float64)
        oq, tq = quiet.step_and_maybe_reset(tq)
        on, tn = noisy.step_and_maybe_reset(tn)
        y = on["next", "observation"][:, :4]
        assert torch.allclose(on["next", "reward"][:, 0], -(y ** 2).sum(1))
        diffs.append(y - oq["next", "observation"][:, :4])
    d = torch.stack(diffs)
    assert abs(float(d.std()) - 0.01) < 0.0005                     # 76,800 draws: the RMS asked for
    assert abs(float(d[1:].flatten(1).mul(d[:-1].flatten(1)).mean()) / 1e-4) < 0.02   # white: no lag-1 correlation
    with pytest.raises(BadInput, match="sensor_noise_v"):
        make_env("fir", batch_size=2, sensor_noise_v=-0.1)


def test_exciter_groups_drive_the_rows_of_a_group_with_one_realisation():
    """exciter_groups=G (common random numbers): with zero drives the rows of a group read the same
    vibration and other groups other vibration; a row reset alone rejoins its group's running exciter
    in the steady state (as its group-mates read), a group reset together gets a new realisation."""
    env = make_env("fir", batch_size=6, scenario="noise", seed=1, max_steps=10**6, exciter_groups=3)
    assert env.exciter_group.tolist() == [0, 0, 1, 1, 2, 2]
    td = env.reset()
    td["action"] = torch.zeros(6, 4)
    for _ in range(137):
        out, td = env.step_and_maybe_reset(td)
    y = out["next", "observation"]
    assert torch.equal(y[0], y[1]) and torch.equal(y[4], y[5])
    assert float((y[0] - y[2]).abs().max()) > 1e-3
    alone = torch.zeros(6, 1, dtype=torch.bool)
    alone[1] = True
    td = env.reset(td.set("_reset", alone))
    assert int(td["step_count"][1]) == 0 and int(td["step_count"][0]) == 137
    assert torch.allclose(td["observation"][1], td["observation"][0], atol=1e-6)   # float64 preroll, float32 kernel
    together = torch.zeros(6, 1, dtype=torch.bool)
    together[2:4] = True
    before = td["observation"][2].clone()
    td = env.reset(td.set("_reset", together))
    assert torch.equal(td["observation"][2], td["observation"][3])
    assert float((td["observation"][2] - before).abs().max()) > 1e-3
    td["action"] = torch.zeros(6, 4)
    out = env.step(td)["next", "observation"]
    assert torch.allclose(out[0], out[1], atol=1e-6) and torch.equal(out[2], out[3])
    noisy = make_env("fir", batch_size=4, scenario="noise", seed=1, sensor_noise_v=0.01, exciter_groups=2)
    tn = noisy.reset()
    tn["action"] = torch.zeros(4, 4)
    yn = noisy.step(tn)["next", "observation"]
    assert torch.equal(yn[0], yn[1]) and not torch.equal(yn[1], yn[2])    # a group shares its noise too
    ode = make_env("ode", batch_size=4, exciter_groups=2, max_steps=50)   # starts from rest; resets at 50
    to = ode.reset()
    to["action"] = torch.zeros(4, 4)
    for _ in range(120):
        oo, to = ode.step_and_maybe_reset(to)
    yo = oo["next", "observation"]
    assert torch.equal(yo[0], yo[1]) and not torch.equal(yo[1], yo[2])
    for bad in (-1, 4, 7):
        with pytest.raises(BadInput, match="exciter_groups"):
            make_env("fir", batch_size=6, exciter_groups=bad)
