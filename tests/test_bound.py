"""``bound``: the causal Wiener feed-forward optimum on the true plant; no controller beats it.

"Beats" means: a mean-square residual (all sensors, the scored window) below the bound's by more
than 0.1 % of the bound's plus 1e-9 of the uncontrolled one (round-off). The suite runs on a
short plant file (the shipped plant's first 12 taps) so that every design is quick."""
from __future__ import annotations

import numpy as np
import pytest

from agents.registry import controller_names
from bench.evaluate import evaluate
from plants.errors import BadInput
from plants.fir import save_plant_file
from plants.registry import design_model_weights


@pytest.fixture(scope="module")
def short_plant(tmp_path_factory):
    path = tmp_path_factory.mktemp("plant") / "short.npz"
    save_plant_file(path, design_model_weights("fir")[:, :, :12], 1000.0, "truncated", "test_bound")
    return f"fir:{path}"


def ms_residual(ev):
    w = ev.warmup_samples
    return float(np.mean(ev.controlled.sensors[:, w:] ** 2)), float(np.mean(ev.uncontrolled.sensors[:, w:] ** 2))


def test_bound_cancels_the_tones_on_the_shipped_plant():
    ev = evaluate("bound", plant="fir", scenario="sim1", seconds=4, warmup=2, options={"design_seconds": 6.0})
    ctl, unc = ms_residual(ev)
    assert ctl < 1e-6 * unc
    assert ev.results[0]["actuator_max_abs_v"] < 2.0


def test_unknown_option_refused():
    with pytest.raises(BadInput, match="unknown option"):
        evaluate("bound", plant="fir", scenario="sim1", seconds=1, warmup=0, options={"tap": 3})


@pytest.mark.parametrize("scenario", ["sim1", "noise"])
def test_no_controller_beats_the_bound(short_plant, scenario):
    kw = dict(plant=short_plant, model=short_plant, scenario=scenario, seconds=3, warmup=2)
    bound_ms, unc_ms = ms_residual(evaluate("bound", options={"design_seconds": 5.0}, **kw))
    checked = []
    for name in controller_names():
        if name == "bound":
            continue
        try:
            ev = evaluate(name, **kw)
        except BadInput as exc:
            if "no shipped policy" in str(exc) or "not available" in str(exc):
                continue  # a policy or module that does not exist in this version
            raise
        ctl_ms, _ = ms_residual(ev)
        assert not ctl_ms < bound_ms * (1 - 1e-3) - 1e-9 * unc_ms, (name, ctl_ms, bound_ms)
        checked.append(name)
    assert {"none", "fxlms", "fxlms-fb", "lqr", "lqg"} <= set(checked)


def test_bound_keeps_within_the_drive_limit_on_weak_perturbed_members():
    """perturbed:medium rows 0 and 2 (seed 0) need more than 2 V to cancel sim1 exactly: the bound
    raises its effort penalty for them instead of being clipped, and still removes most of each peak."""
    ev = evaluate("bound", plant="perturbed:medium", scenario="sim1", seconds=4, warmup=2, batch=4,
                  options={"design_seconds": 6.0})
    info = ev.results[0]["controller_info"]
    assert info["limited_rows"], info
    for r in ev.results:
        assert r["actuator_max_abs_v"] < 2.0 and r["stable"]
        assert min(p["reduction_pct"] for p in r["psd_peaks"]) > 80.0
