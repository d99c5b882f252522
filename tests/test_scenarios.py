"""Exciter scenarios: deterministic by seed, the forms of the contract, clear refusals."""
import numpy as np
import pytest

from bench.metrics import psd
from plants.errors import BadInput
from plants.scenarios import make_scenario


@pytest.mark.parametrize("spec", ["sim1", "exp2", "exp3", "noise", "tones:52,55@0.1,0.2", "band:40-70", "chirp:50-60"])
def test_same_seed_same_signal_other_seed_other_signal(spec):
    s = make_scenario(spec)
    np.testing.assert_array_equal(s.drive(3000, seed=4), s.drive(3000, seed=4))
    if spec.startswith("chirp"):
        return  # a sweep has no randomness
    assert not np.allclose(s.drive(3000, seed=4), s.drive(3000, seed=5))


def test_batch_rows_use_consecutive_seeds():
    s = make_scenario("noise")
    np.testing.assert_array_equal(s.drive(1000, seed=3, batch=2)[1], s.drive(1000, seed=4)[0])


def test_noise_is_band_limited_to_50_60_hz_with_the_stated_rms():
    x = make_scenario("noise").drive(60000, seed=1)[0]
    f, p = psd(x[:, None], 1000.0)
    inside = p[(f > 50) & (f < 60)].sum()
    assert inside / p.sum() > 0.9
    assert abs(x.std() - 0.30) < 0.03


def test_exp3_amplitudes_differ_strongly_from_exp2():
    a2, a3 = np.array(make_scenario("exp2").amps_v), np.array(make_scenario("exp3").amps_v)
    assert make_scenario("exp2").tones_hz == make_scenario("exp3").tones_hz
    assert np.max(np.abs(np.log(a3 / a2))) > np.log(2)


@pytest.mark.parametrize("bad", ["tones:52,abc", "tones:-5", "tones:600", "tones:52,55@0.1", "band:60-50",
                                 "chirp:0-10", "sine", "tones:52@-1"])
def test_malformed_scenarios_are_refused(bad):
    with pytest.raises(BadInput):
        make_scenario(bad)
