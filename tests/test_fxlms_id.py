"""fxlms-id: FxLMS that identifies the secondary paths of the plant it runs on (agents/fxlms_id.py)."""
from __future__ import annotations

import numpy as np
import pytest

from agents.base import DesignContext
from agents.fxlms_id import IdentifiedFxLMS, identify_paths
from bench.evaluate import evaluate
from plants.errors import BadInput
from plants.registry import make_plant

MEMBER = "perturbed:medium:21"   # nominal-model fxlms amplifies sensor 2 there (RMS -55 %, a tone -400 %)


def test_least_squares_recovers_known_paths_from_a_probe_under_a_tonal_disturbance():
    rng = np.random.default_rng(3)
    w = rng.normal(0, 0.2, (4, 5, 10))
    t = np.arange(3000)
    x0 = 0.4 * np.sin(2 * np.pi * 0.052 * t) + 0.3 * np.sin(2 * np.pi * 0.058 * t)
    u = 0.05 * rng.standard_normal((3000, 4))
    x = np.column_stack([x0, u])
    y = np.stack([sum(np.convolve(x[:, i], w[j, i])[:3000] for i in range(5)) for j in range(4)], axis=1)
    y += 1e-4 * rng.standard_normal(y.shape)
    _, s, resid = identify_paths(x0, u, y, taps=10, ridge=1e-6)
    assert np.abs(s - w[:, 1:]).max() < 0.02 * np.abs(w[:, 1:]).max()
    assert resid < 0.01


def test_it_identifies_the_member_it_runs_on_not_the_design_model():
    ctl = IdentifiedFxLMS(DesignContext(plant=MEMBER, seed=21))
    ev = evaluate(ctl, plant=MEMBER, scenario="sim1", seconds=0.5, warmup=1.5, seed=21)
    true_s = make_plant(MEMBER).weights[:, 1:]
    nominal = make_plant("fir").weights[:, 1:]
    rel = lambda s: float(np.linalg.norm(s - true_s) / np.linalg.norm(true_s))  # noqa: E731
    assert ctl.identified and ev.results[0]["controller_info"]["identified"]
    assert rel(ctl.paths[0]) < 0.03                 # measured 0.009
    assert rel(nominal) > 0.3                       # the model fxlms is given is far off


def test_where_nominal_fxlms_amplifies_a_sensor_fxlms_id_reduces_every_sensor():
    kw = dict(plant=MEMBER, scenario="sim1", seconds=4, warmup=2, seed=21)
    nominal = evaluate("fxlms", **kw).results[0]
    identified = evaluate("fxlms-id", **kw).results[0]
    assert min(nominal["rms"]["reduction_pct"]) < -20
    assert min(identified["rms"]["reduction_pct"]) > 40
    assert min(p["reduction_pct"] for p in identified["psd_peaks"]) > 50
    assert identified["stable"] and not identified["controller_info"]["diverged"]


def test_batch_row_r_is_the_run_alone_with_seed_r():
    batch = evaluate("fxlms-id", plant="perturbed:easy", scenario="sim1", seconds=1, warmup=1.5, batch=2)
    alone = evaluate("fxlms-id", plant="perturbed:easy:1", scenario="sim1", seconds=1, warmup=1.5, seed=1)
    np.testing.assert_allclose(batch.controlled.sensors[1], alone.controlled.sensors[0], rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("option, value, needle", [
    ("id_seconds", 0.0, "id_seconds"), ("probe_v", 0.0, "probe_v"), ("probe_v", 3.0, "probe_v"),
    ("id_ridge", -1.0, "id_ridge"), ("precondition", True, "precondition"), ("mu", -1.0, "mu"),
    ("probe", 0.1, "unknown option 'probe'"), ("id_taps", -5, "id_taps"), ("watchdog_ratio", 0.5, "watchdog_ratio"),
])
def test_bad_options_are_refused_with_their_name(option, value, needle):
    with pytest.raises(BadInput, match=needle):
        IdentifiedFxLMS(DesignContext(options={option: value}))


def test_it_does_no_harm_where_the_effort_limited_optimum_worsens_a_sensor():
    """perturbed:medium:13 needs more than +-2 V to cancel its tones: the oracle's effort-limited Wiener
    solution (bound) lets sensor 3 grow at 55 Hz; fxlms-id's design reweights the sensors its identified
    model predicts to grow, so no sensor and no tone gets worse."""
    kw = dict(plant="perturbed:medium:13", scenario="sim1", seconds=10, warmup=2, seed=13)
    oracle = evaluate("bound", **kw).results[0]
    ours = evaluate("fxlms-id", **kw)
    res = ours.results[0]
    assert min(p["reduction_pct"] for p in oracle["psd_peaks"]) < -10
    assert min(p["reduction_pct"] for p in res["psd_peaks"]) > 0
    assert min(res["rms"]["reduction_pct"]) > 0
    assert ours.controlled.info["identified"]


def test_where_its_model_is_wrong_the_watchdog_stops_control_instead_of_amplifying():
    """On the rig emulator under exp2 the 50-tap identified model misses the rig (lightly damped modes,
    cubic isolators): without the watchdog the loop grew to -45 % RMS; with it the row is stopped."""
    res = evaluate("fxlms-id", plant="rig", scenario="exp2", seconds=4, warmup=2).results[0]
    off = evaluate("fxlms-id", plant="rig", scenario="exp2", seconds=4, warmup=2,
                   options={"watchdog_ratio": 1e6}).results[0]
    assert res["controller_info"]["stopped_rows"] == 1
    assert min(res["rms"]["reduction_pct"]) > -1.0
    assert min(off["rms"]["reduction_pct"]) < -10.0


def test_a_longer_fit_from_a_longer_probe_controls_the_rig_where_the_50_tap_one_is_stopped():
    """The rig emulator rings longer than 50 ms: 150 taps from 3 s of probing leave 5 % of its sensor
    signal unexplained (50 taps from 1.5 s: 24 %), and then control works on exp2 too (measured RMS
    84-92 %)."""
    res = evaluate("fxlms-id", plant="rig", scenario="exp2", seconds=4, warmup=4,
                   options={"id_taps": 150, "id_seconds": 3.0}).results[0]
    assert res["controller_info"]["id_residual_rel"] < 0.1 and res["controller_info"]["stopped_rows"] == 0
    assert min(res["rms"]["reduction_pct"]) > 70
