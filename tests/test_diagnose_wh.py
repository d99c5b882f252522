"""On real measured data nobody here wrote (the Wiener-Hammerstein benchmark, 2009), diagnose names an
even nonlinearity, places it where it explains the data, and at least halves the validation error."""
from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from plants.diagnose import diagnose  # noqa: E402
from plants.measurements import Measurement, load_measurement  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "wiener_hammerstein_2009" / "WienerHammerBenchMark.mat"


@pytest.fixture(scope="module")
def wh() -> Measurement:
    if not DATA.exists():
        pytest.skip(f"Wiener-Hammerstein benchmark data not found at {DATA} (shared/ beside the repository)")
    return load_measurement(DATA, inputs=["uBenchMark"], outputs=["yBenchMark"])


def test_the_file_reads_as_documented(wh):
    assert wh.fs_hz == 51200.0 and wh.inputs.shape == (188000, 1) and wh.outputs.shape == (188000, 1)


def test_even_nonlinearity_found_on_the_input_side_and_halves_the_error(wh):
    sl = slice(5200, 45200)  # 40000 samples of the customary range keep the test fast
    part = Measurement(wh.path, wh.inputs[sl], wh.outputs[sl], wh.input_names, wh.output_names, wh.fs_hz)
    doc = diagnose(part, taps=50, max_effects=1)
    e = doc["effects"][0]
    assert e["kind"] == "even" and e["params"]["where"] == "input", e
    assert e["nmse_after"][0] <= 0.5 * doc["nmse_before"][0]
    assert np.isfinite(doc["nmse_after"][0])
