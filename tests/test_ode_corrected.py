"""The residual loop closed on the paper's failed model: ode-corrected explains the rig records."""
import numpy as np
import pytest

from plants.ode_corrected import (CORRECTED_FILE, Correction, Mode, build, load_data, make_ode_corrected_plant,
                                  simulate, validation_nmse, _correction_from_json)


@pytest.fixture(scope="module")
def data():
    from plants.identify import shipped_records

    return load_data(shipped_records())


def stored():
    import json

    with np.load(CORRECTED_FILE, allow_pickle=False) as z:
        return _correction_from_json(json.loads(str(z["correction"]))), json.loads(str(z["report"]))


def test_adding_what_the_model_lacked_cuts_the_validation_error_tenfold(data):
    corr, _ = stored()
    before = validation_nmse(data, Correction()).mean()
    after = validation_nmse(data, corr).mean()
    assert before > 0.9, "the 3-DOF model does not explain the in-band rig response (the paper's failure)"
    assert after < before / 10


def test_the_loop_finds_the_in_band_flexible_mode_and_a_drive_lag(data):
    corr, report = stored()
    kinds = [st["effect"]["kind"] for st in report["steps"][1:]]
    assert kinds[0] == "resonance" and "lag" in kinds or "delay" in kinds
    in_band = [m for m in corr.modes if 50 < m.frequency_hz < 60]
    assert len(in_band) == 1
    assert abs(in_band[0].frequency_hz - 54.3) < 1.0 and 0.01 <= in_band[0].damping <= 0.05
    assert corr.lag_s > 0 or corr.delay_samples > 0


def test_ode_corrected_is_a_stable_plant_of_the_family():
    p = make_ode_corrected_plant(batch_size=2)
    assert np.max(np.abs(np.linalg.eigvals(p.a))) < 1
    y = p.simulate(np.ones((2, 100, 5)))
    assert y.shape == (2, 100, 4) and np.all(np.isfinite(y))


def test_delay_register_delays_exactly():
    rng = np.random.default_rng(0)
    u = rng.standard_normal((200, 5))
    y0 = simulate(*build(Correction()), u)
    for k in (1, 3):
        yk = simulate(*build(Correction(delay_samples=k)), u)
        np.testing.assert_allclose(yk[k:], y0[:-k], atol=1e-12)
        np.testing.assert_allclose(yk[:k], 0, atol=1e-12)


def test_a_mode_adds_its_rank_one_resonant_response():
    rng = np.random.default_rng(1)
    u = np.zeros((4000, 5))
    u[:, 2] = np.sin(2 * np.pi * 54.0 * np.arange(4000) / 1000)
    m = Mode(54.0, 0.02, tuple(rng.standard_normal(5)), tuple(rng.standard_normal(4)))
    extra = simulate(*build(Correction(modes=(m,))), u) - simulate(*build(Correction()), u)
    # steady-state amplitude of a 2 % mode at resonance: gain ~ 1/(2 zeta) times the direct term
    amp = np.abs(extra[2000:]).max(axis=0)
    expected = np.abs(np.array(m.sensor_gain) * m.input_gain[2]) / (2 * 0.02)
    np.testing.assert_allclose(amp, expected, rtol=0.1)
