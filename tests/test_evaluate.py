"""Closed-loop evaluation and its command line: the contract's JSON, the paper's scores, refusals."""
import json
import subprocess
import sys

import numpy as np
import pytest

from agents.base import Controller
from bench.evaluate import evaluate
from bench.metrics import psd_peaks, reduction_pct

CLI = [sys.executable, "-m", "bench.cli"]


def run_cli(*args):
    return subprocess.run(CLI + list(args), capture_output=True, text=True, timeout=300)


def test_evaluate_none_prints_the_contract_json_with_zero_reduction_and_12_peaks():
    r = run_cli("evaluate", "none", "--plant", "fir", "--scenario", "sim1", "--seconds", "5", "--warmup", "1", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert set(doc) >= {"controller", "plant", "scenario", "seed", "seconds", "fs", "rms", "psd_peaks",
                        "actuator_max_abs_v", "stable"}
    assert len(doc["psd_peaks"]) == 12
    assert {p["freq_hz"] for p in doc["psd_peaks"]} == {52.0, 55.0, 58.0}
    np.testing.assert_allclose(doc["rms"]["reduction_pct"], 0, atol=1e-9)
    np.testing.assert_allclose([p["reduction_pct"] for p in doc["psd_peaks"]], 0, atol=1e-9)
    assert doc["stable"] is True and doc["actuator_max_abs_v"] == 0


def test_noise_scenario_reports_one_band_peak_per_sensor():
    res = evaluate("none", plant="fir", scenario="noise", seconds=5, warmup=1).results[0]
    assert len(res["psd_peaks"]) == 4
    assert all(50 <= p["freq_hz"] <= 60 for p in res["psd_peaks"])


def test_rig_results_are_labelled_emulated_experiments():
    res = evaluate("none", plant="rig", scenario="sim1", seconds=2, warmup=0.5).results[0]
    assert res["kind"] == "emulated experiment"


class HalfCancel(Controller):
    """A feed-forward oracle on a plant whose every path is a pure gain: cancels half the response."""

    name = "half"
    uses_reference = True

    def reset(self, batch_size):
        pass

    def step(self, sensors_v, reference_v=None):
        return np.repeat(-0.5 * reference_v[:, None], 4, axis=1) / 4


def test_scores_measure_what_the_controller_did():
    from plants.fir import FIRPlant
    import plants.registry as reg

    w = np.zeros((4, 5, 3))
    w[:, :, 1] = 1.0  # y_j(n) = sum_i x_i(n-1)
    orig = reg.make_plant
    try:
        reg.make_plant = lambda name, batch_size=1, seed=0, dtype=np.float64: FIRPlant(w, batch_size=batch_size)
        res = evaluate(HalfCancel(), plant="fir", scenario="sim1", seconds=5, warmup=1).results[0]
    finally:
        reg.make_plant = orig
    np.testing.assert_allclose(res["rms"]["reduction_pct"], 50, atol=1e-6)
    np.testing.assert_allclose([p["reduction_pct"] for p in res["psd_peaks"]], 75, atol=1e-6)  # power: 1 - 0.5^2


def test_psd_peak_is_the_maximum_within_half_a_hertz():
    fs = 1000.0
    t = np.arange(30000) / fs
    y = np.sin(2 * np.pi * 55.3 * t)[:, None]
    peaks = psd_peaks(y, 0.1 * y, fs, tones_hz=(55.0,))
    assert peaks[0]["reduction_pct"] == pytest.approx(99.0)
    assert reduction_pct(2.0, 1.0) == 50.0


class Exploding(Controller):
    name = "exploding"

    def reset(self, batch_size):
        self.k = 0

    def step(self, sensors_v, reference_v=None):
        self.k += 1
        return np.full((len(sensors_v), 4), np.nan if self.k > 10 else 1e9)


def test_a_controller_emitting_nan_is_reported_unstable_and_drives_stay_clipped():
    ev = evaluate(Exploding(), plant="fir", scenario="sim1", seconds=1, warmup=0)
    res = ev.results[0]
    assert res["stable"] is False
    assert np.all(np.abs(ev.controlled.drives) <= 2.0)


@pytest.mark.parametrize("args, needle", [
    (["evaluate", "nonesuch"], "unknown controller"),
    (["evaluate", "none", "--plant", "firr"], "unknown plant"),
    (["evaluate", "none", "--scenario", "tones:52,abc"], "tones:52,abc"),
    (["evaluate", "none", "--scenario", "tones:700"], "700"),
    (["evaluate", "none", "--scenario", "tones:52,55@0.1"], "amplitudes"),
    (["evaluate", "none", "--seconds", "0"], "--seconds"),
    (["evaluate", "none", "--option", "mu=1"], "takes no options"),
    (["evaluate", "none", "--seed", "-1"], "--seed must be >= 0, got -1"),
    (["evaluate", "none", "--warmup", "nan"], "--warmup must be >= 0, got nan"),
    # a mistyped duration is refused before the runs try to allocate terabytes
    (["evaluate", "none", "--warmup", "1e9"], "must be at most 36,000 s of plant time"),
    (["evaluate", "none", "--seconds", "400", "--batch", "100"], "got 100 x 405 s"),
])
def test_bad_input_exits_2_with_one_line(args, needle):
    r = run_cli(*args)
    assert r.returncode == 2
    lines = [l for l in r.stderr.strip().splitlines() if l]
    assert len(lines) == 1 and needle in lines[0], r.stderr


class RunawayPlant:
    """A fake plant whose rows listed in ``runaway`` answer NaN / +-1e6 V from sample ``at`` on."""

    linear = False

    def __init__(self, batch_size, runaway, at=5):
        self.batch_size, self.runaway, self.at = batch_size, list(runaway), at

    def reset(self, mask=None):
        self.n = 0

    def step(self, drive_v):
        self.n += 1
        y = np.tile(0.1 * np.arange(1, 5), (self.batch_size, 1)) + drive_v[:, 1:]
        if self.n > self.at:
            y[self.runaway, 0] = np.nan
            y[self.runaway, 1] = 1e6
            y[self.runaway, 2] = -np.inf
        return y


def test_a_runaway_row_is_marked_unstable_and_held_in_range_while_the_others_go_on():
    from agents.base import NoControl
    from bench.evaluate import UNBOUNDED_V, run_loop

    x0 = np.zeros((3, 20))
    run = run_loop(RunawayPlant(3, runaway=[1]), NoControl(), x0)
    assert run.stable.tolist() == [True, False, True]
    np.testing.assert_array_equal(run.sensors[[0, 2]], np.tile(0.1 * np.arange(1, 5), (2, 20, 1)))
    bad = run.sensors[1, 5:]                          # from the sixth sample on: NaN -> 0, others clipped
    np.testing.assert_array_equal(bad, np.tile([0.0, UNBOUNDED_V, -UNBOUNDED_V, 0.4], (15, 1)))


def test_when_every_row_runs_away_the_loop_stops_and_holds_the_last_sample():
    from agents.base import NoControl
    from bench.evaluate import run_loop

    run = run_loop(RunawayPlant(2, runaway=[0, 1], at=3), NoControl(), np.zeros((2, 50)))
    assert not run.stable.any()
    assert np.all(run.sensors[:, 3:] == run.sensors[:, 3:4])    # held from the first runaway sample on
    assert np.isfinite(run.sensors).all()
