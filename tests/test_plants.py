"""The plant family: physics pinned by golden trajectories, the rig's required features, the
paper's identification check, the ODE model's stability, the perturbation tiers."""
import numpy as np
import pytest

from plants.errors import BadInput
from plants.golden import PLANTS, golden_file, response
from plants.registry import make_plant, parse_plant_name


@pytest.mark.parametrize("name", PLANTS)
def test_golden_trajectory_pins_the_physics(name):
    stored = np.load(golden_file(name))["sensors"]
    np.testing.assert_allclose(response(name), stored, rtol=0, atol=1e-12,
                               err_msg=f"{name} physics changed: if deliberate, run `python -m plants.golden`")


def test_rig_has_rigid_and_lightly_damped_in_band_flexible_modes():
    from plants.rig import build_model

    ev = np.linalg.eigvals(build_model().a_c)
    osc = ev[ev.imag > 1e-6]
    f_hz = np.abs(osc) / (2 * np.pi)
    zeta = -osc.real / np.abs(osc)
    assert (f_hz < 30).sum() >= 3, "heave, roll and pitch"
    flexible = (f_hz > 30) & (zeta < 0.05)
    assert flexible.sum() >= 3
    in_band = flexible & (f_hz > 50) & (f_hz < 60)
    assert in_band.sum() == 1 and 0.01 <= zeta[in_band][0] <= 0.03


def test_rig_is_nonlinear_hardening_and_has_latency():
    from plants.rig import RigParameters, RigPlant

    quiet = RigParameters(sensor_noise_v=0.0, quantise=False)
    linear = RigParameters(sensor_noise_v=0.0, quantise=False, isolator_beta_per_m2=0.0)
    assert np.allclose(RigPlant(params=quiet).step(np.array([[0, 1.0, 0, 0, 0]])), 0), "one sample of loop latency"
    t = np.arange(2000) / 1000
    drive = np.zeros((1, 2000, 5))
    drive[0, :, 1:] = 1.5 * np.sin(2 * np.pi * 18 * t)[:, None]  # near heave, large amplitude

    def nonlinearity(scale):
        hard = RigPlant(params=quiet).simulate(drive * scale)
        lin = RigPlant(params=linear).simulate(drive * scale)
        return np.abs(hard - lin).max() / np.abs(lin).max()

    assert nonlinearity(1.0) > 0.01, "isolators harden at large amplitude"
    assert nonlinearity(0.01) < 1e-3 * nonlinearity(1.0) * 10, "and are linear at small amplitude"


def test_rig_sensors_are_quantised_to_16_bits():
    from plants.rig import RigPlant

    rig = RigPlant()
    t = np.arange(500) / 1000
    drive = np.zeros((1, 500, 5))
    drive[0, :, 0] = 0.3 * np.sin(2 * np.pi * 55 * t)
    y = rig.simulate(drive)
    lsb = 20.0 / 2**16
    np.testing.assert_allclose(y / lsb, np.round(y / lsb), atol=1e-6)


def test_sim1_uncontrolled_rms_has_the_papers_order_and_52hz_leads():
    from bench.evaluate import evaluate

    res = evaluate("none", plant="fir", scenario="sim1", seconds=10, warmup=2).results[0]
    rms = np.array(res["rms"]["uncontrolled"])
    assert np.all((rms > 0.05) & (rms < 0.15)), rms
    for s in range(1, 5):
        peaks = {p["freq_hz"]: p["uncontrolled"] for p in res["psd_peaks"] if p["sensor"] == s}
        assert max(peaks, key=peaks.get) == 52.0


def test_identification_meets_the_papers_check_on_all_20_paths():
    from plants.identify import identify_shipped

    r = identify_shipped()
    assert r.nmse.shape == (4, 5) and np.all(r.nmse < 0.20), r.nmse


def test_shipped_fir_has_bounded_gain_outside_the_identified_band():
    from plants.fir import load_fir_plant

    gain = np.abs(load_fir_plant().frequency_response([0.0, 10.0, 30.0, 80.0, 120.0, 200.0, 500.0]))
    assert gain.max() < 2.0, "plain LS on 50-60 Hz records reaches 79 V/V here"


def test_shipped_fir_plant_is_the_identification_of_the_shipped_records():
    from plants.fir import SHIPPED_PLANT, load_plant_file
    from plants.identify import identify_shipped

    np.testing.assert_allclose(load_plant_file(SHIPPED_PLANT)["weights"], identify_shipped().weights, atol=1e-9)


def test_fir_broadband_is_the_600_tap_identification_of_the_broadband_record():
    """The shipped ``fir-broadband`` is what its note's command makes (ridge, 600 taps, the 20-s
    record with all five inputs driven by 5-200 Hz noise); its held-out NMSE is below 0.2 % on every
    path (0.05-0.07 % measured; the 50-tap ``fir`` has up to 15 %)."""
    from plants.fir import load_plant_file
    from plants.identify import identify
    from plants.measurements import load_measurement
    from plants.registry import BROADBAND_FILE, BROADBAND_TAPS

    shipped = load_plant_file(BROADBAND_FILE)
    r = identify([load_measurement(BROADBAND_FILE.with_name("rig_broadband.npz"))], taps=BROADBAND_TAPS)
    np.testing.assert_allclose(shipped["weights"], r.weights, atol=1e-9)
    assert np.all(r.nmse < 0.002), r.nmse


def _rig_linear_response(f_hz):
    """(4, 5, F) frequency response of the rig emulator's linear part (isolators linear, no sensor
    noise, no quantisation) from its 3,000-sample impulse responses."""
    import dataclasses

    from plants.rig import RigParameters, RigPlant

    params = dataclasses.replace(RigParameters(), isolator_beta_per_m2=0.0, sensor_noise_v=0.0, quantise=False)
    n = 3000
    impulse = np.zeros((5, n, 5))
    impulse[np.arange(5), 0, np.arange(5)] = 1.0
    ir = np.transpose(RigPlant(5, params=params).simulate(impulse), (2, 0, 1))        # (4, 5, n)
    z = np.exp(-2j * np.pi * np.outer(np.arange(n), f_hz) / 1000.0)
    return ir @ z


def test_the_broadband_model_is_the_rigs_linear_part_out_of_band_where_fir_is_not():
    """Relative error ||G - G_rig|| / ||G_rig|| (all 20 paths) of each model against the rig emulator's
    linear part: ``fir-broadband`` within 15 % over 10-200 Hz (8.5 % at the 38 Hz mode, 3.5 % above
    45 Hz, measured); ``fir``, identified in 50-60 Hz only, is off by more than 100 % out of band."""
    from plants.registry import make_plant

    f = np.arange(10.0, 201.0)
    g_rig = _rig_linear_response(f)
    err = {name: np.linalg.norm(make_plant(name).frequency_response(f) - g_rig, axis=(0, 1))
           / np.linalg.norm(g_rig, axis=(0, 1)) for name in ("fir", "fir-broadband")}
    assert err["fir-broadband"].max() < 0.15, err["fir-broadband"].max()
    assert err["fir-broadband"][f >= 45].max() < 0.05
    out_of_band = (f < 45) | (f > 65)
    assert err["fir"][out_of_band].max() > 1.0


def test_lms_converges_towards_least_squares():
    from plants.identify import identify, shipped_records

    recs = shipped_records()[:1]
    ls = identify(recs, method="ls", require_all=False).nmse[:, 0]
    one = identify(recs, method="lms", epochs=1, require_all=False).nmse[:, 0]
    three = identify(recs, method="lms", epochs=3, require_all=False).nmse[:, 0]
    assert np.all(three < one) and np.all(three >= ls - 1e-9)


def test_ode_model_is_open_loop_stable_and_lacks_the_flexible_mode():
    from plants.ode import ode_continuous, ode_discrete

    assert np.all(np.linalg.eigvals(ode_continuous().A).real < 0)
    assert np.max(np.abs(np.linalg.eigvals(ode_discrete().A))) < 1
    f_hz = np.abs(np.linalg.eigvals(ode_continuous().A)) / (2 * np.pi)
    assert np.all(f_hz < 30), "only heave, roll and pitch"


def test_perturbed_members_are_reproducible_and_spread_with_the_tier():
    from plants.fir import load_fir_plant
    from plants.perturb import perturb_weights

    w = load_fir_plant().weights
    np.testing.assert_array_equal(perturb_weights(w, "hard", 7), perturb_weights(w, "hard", 7))
    assert not np.allclose(perturb_weights(w, "hard", 7), perturb_weights(w, "hard", 8))
    nominal = load_fir_plant().frequency_response([55.0])[..., 0]

    def spread(tier):
        errs = [np.abs(np.abs(make_plant(f"perturbed:{tier}:{s}").frequency_response([55.0])[..., 0]) / np.abs(nominal) - 1)
                for s in range(8)]
        return np.median(errs)

    assert spread("easy") < spread("medium") < spread("hard")


def test_perturbed_tier_gives_one_member_per_batch_row():
    p = make_plant("perturbed:easy", batch_size=3, seed=5)
    assert p.weights.shape[0] == 3
    np.testing.assert_allclose(p.weights[1], make_plant("perturbed:easy:6").weights)


@pytest.mark.parametrize("bad", ["firr", "perturbed:extreme:1", "perturbed:easy:x", "perturbed:easy:-1", "fir:", ""])
def test_bad_plant_names_are_refused_with_what_is_accepted(bad):
    with pytest.raises(BadInput, match="accepted|TIER|SEED|PATH"):
        parse_plant_name(bad)


def test_truncated_or_misshaped_plant_file_is_refused(tmp_path):
    from plants.fir import SHIPPED_PLANT, load_plant_file, save_plant_file

    cut = tmp_path / "cut.npz"
    cut.write_bytes(SHIPPED_PLANT.read_bytes()[:500])
    with pytest.raises(BadInput, match="cut.npz"):
        load_plant_file(cut)
    with pytest.raises(ValueError):
        save_plant_file(tmp_path / "w.npz", np.zeros((4, 4, 50)), 1000.0, "ls", "")
    np.savez(tmp_path / "shape.npz", weights=np.zeros((4, 4, 50)))
    with pytest.raises(BadInput, match="shape"):
        load_plant_file(tmp_path / "shape.npz")
