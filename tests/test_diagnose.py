"""`avcbench diagnose` finds the one effect a synthetic record hides, with sensible parameters, and cuts
the validation error; it finds nothing on clean records; it refuses bad or short input cleanly."""
from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from plants.diagnose import diagnose, min_samples  # noqa: E402
from plants.errors import BadInput  # noqa: E402
from plants.measurements import Measurement, save_measurement  # noqa: E402
from plants.synth import make_record  # noqa: E402

# (kind, where, strength, n_in, n_out, fs_hz, seed)
CASES = [
    ("delay", None, 1.0, 2, 1, 1000.0, 11),
    ("delay", None, 0.5, 1, 3, 250.0, 12),
    ("resonance", None, 1.0, 2, 2, 1000.0, 13),
    ("resonance", None, 0.5, 3, 1, 48000.0, 14),
    ("cubic", "feedback", 1.0, 1, 2, 1000.0, 15),
    ("cubic", "input", 1.0, 2, 2, 2000.0, 16),
    ("cubic", "output", 1.0, 1, 1, 1000.0, 17),
    ("even", "input", 0.5, 2, 1, 1000.0, 18),
    ("even", "output", 1.0, 1, 2, 500.0, 19),
    ("saturation", None, 1.0, 2, 2, 1000.0, 20),
    ("saturation", None, 2.0, 1, 1, 100.0, 21),
    ("tone", None, 1.0, 2, 4, 1000.0, 22),
    ("tone", None, 0.2, 1, 1, 51200.0, 23),
    ("offset", None, 1.0, 2, 2, 1000.0, 24),
]


def _id(case):
    kind, where, strength, n_in, n_out, fs, seed = case
    return f"{kind}{'-' + where if where else ''}-s{strength}-{n_in}x{n_out}-{fs:g}Hz"


@pytest.mark.parametrize("case", CASES, ids=[_id(c) for c in CASES])
def test_the_hidden_effect_is_found_named_and_explains_the_residual(case):
    kind, where, strength, n_in, n_out, fs, seed = case
    m, truth = make_record(kind, strength=strength, n_in=n_in, n_out=n_out, fs_hz=fs, seconds=12000 / fs,
                           seed=seed, where=where)  # 12000 samples whatever the rate
    doc = diagnose(m, taps=50)
    assert doc["effects"], f"no effect found; truth {truth}"
    first = doc["effects"][0]
    assert first["kind"] == kind, (first, truth)
    if "input" in truth:
        assert first.get("input") == truth["input"]
    if "channels" in truth and kind in ("tone", "offset"):
        assert first["channels"] == truth["channels"]
    if where is not None:
        assert first["params"]["where"] == where
    p, q = first["params"], truth["params"]
    if kind == "delay":
        assert abs(p["samples"] - q["samples"]) <= 2
    if kind == "resonance":
        assert p["frequency_hz"] == pytest.approx(q["frequency_hz"], rel=0.01)
        assert q["damping"] / 2 < p["damping"] < 2 * q["damping"]
    if kind == "saturation":
        assert p["level"] == pytest.approx(q["level"], rel=0.1)
    if kind == "tone":
        assert p["frequency_hz"] == pytest.approx(q["frequency_hz"], abs=fs / 12000 / 10)
    # the claim of the issue: NMSE after at most half of before, on the validation part, where it acts
    before, after = np.array(doc["nmse_before"]), np.array(first["nmse_after"])
    touched = [doc["outputs"].index(c) for c in truth.get("channels", doc["outputs"])]
    assert np.all(after[touched] <= 0.5 * before[touched]), (before, after)
    # close to the noise floor (noise is 2 % of each output's standard deviation: NMSE about 4e-4)
    assert np.all(np.array(doc["nmse_after"])[touched] < 5e-3)


def test_duffing_restoring_force_is_placed_in_the_feedback_path_10x_better_than_linear():
    m, truth = make_record("cubic", where="feedback", strength=1.0, n_in=1, n_out=1, seed=5, seconds=12.0)
    doc = diagnose(m, taps=50)
    e = doc["effects"][0]
    assert (e["kind"], e["params"]["where"]) == ("cubic", "feedback")
    assert e["nmse_after"][0] * 10 <= doc["nmse_before"][0]


def test_clean_records_yield_no_effect_small_fdr_sample():
    """Ten random clean records (channel counts, rates, white or coloured drive): at most one false
    discovery (the full 40-record check is test_fdr_over_40_clean_records, marked slow)."""
    found = []
    for seed in range(10):
        rng = np.random.default_rng(1000 + seed)
        fs = float(rng.choice([250.0, 1000.0, 51200.0]))
        m, _ = make_record(None, n_in=int(rng.integers(1, 4)), n_out=int(rng.integers(1, 4)), fs_hz=fs,
                           seconds=8000 / fs, seed=seed)
        doc = diagnose(m, taps=30)
        found.append(len(doc["effects"]))
    assert sum(1 for f in found if f) <= 1, found


@pytest.mark.slow
def test_fdr_over_40_clean_records():
    false = 0
    for seed in range(40):
        rng = np.random.default_rng(2000 + seed)
        fs = float(rng.choice([250.0, 1000.0, 51200.0]))
        m, _ = make_record(None, n_in=int(rng.integers(1, 6)), n_out=int(rng.integers(1, 5)), fs_hz=fs,
                           seconds=20000 / fs, seed=100 + seed)
        false += bool(diagnose(m, taps=50)["effects"])
    assert false <= 2  # FDR <= 5 %


def test_json_document_has_the_contract_fields():
    m, _ = make_record("offset", n_in=1, n_out=2, seed=3, seconds=8.0)
    doc = diagnose(m, taps=20)
    assert set(doc) == {"inputs", "outputs", "fs", "samples", "split", "nmse_before", "nmse_after", "effects"}
    assert doc["split"]["estimate"] == int(0.7 * doc["samples"])
    assert doc["split"]["estimate"] + doc["split"]["validate"] == doc["samples"]
    json.dumps(doc, allow_nan=False)
    for e in doc["effects"]:
        assert {"kind", "params", "evidence", "nmse_after"} <= set(e)
        assert {"statistic", "threshold", "p_value"} <= set(e["evidence"])


def test_a_prior_model_prediction_can_be_the_baseline():
    """The lead's ODE-vs-rig use: give the prior's prediction; the loop studies what it leaves."""
    m, truth = make_record("tone", n_in=1, n_out=1, seed=8, seconds=10.0)
    clean, _ = make_record(None, n_in=1, n_out=1, seed=8, seconds=10.0, noise=0.0)
    # a deliberately imperfect prior: the true linear part without the tone, scaled by 0.9
    doc = diagnose(m, taps=50, baseline_prediction=0.9 * clean.outputs)
    kinds = [e["kind"] for e in doc["effects"]]
    assert "tone" in kinds
    assert doc["nmse_after"][0] < 0.5 * doc["nmse_before"][0]


def test_short_record_is_refused_with_the_minimum_stated():
    m, _ = make_record(None, n_in=2, n_out=1, seed=0, seconds=1.0)
    need = min_samples(2, 50)
    with pytest.raises(BadInput, match=rf"has 1000 samples; .*needs at least {need}"):
        diagnose(m, taps=50)


def test_cli_json_report_and_bad_input(tmp_path, capsys):
    from bench.cli import main

    m, _ = make_record("tone", n_in=1, n_out=2, seed=4, seconds=8.0)
    data = tmp_path / "rec.csv"
    save_measurement(data, {"x0": m.inputs[:, 0]}, {"d1": m.outputs[:, 0], "d2": m.outputs[:, 1]}, m.fs_hz)
    with pytest.raises(SystemExit) as ex:
        main(["diagnose", str(data), "--json", "--report", str(tmp_path / "rep"), "--taps", "30"])
    assert ex.value.code == 0
    out = capsys.readouterr().out
    doc = json.loads(out)  # stdout holds exactly one JSON document
    assert doc["effects"][0]["kind"] == "tone"
    names = sorted(p.name for p in (tmp_path / "rep").iterdir())
    assert names == ["correlations.png", "diagnose.json", "report.md", "residual_spectrum.png"]
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "| +tone (d" in text and "statistic" in text

    for args, expected in (([str(data), "--outputs", "d1,d7"], "no column 'd7'"),
                           ([str(data), "--taps", "3000"], "needs at least"),
                           ([str(tmp_path / "missing.csv")], "no such file")):
        with pytest.raises(SystemExit) as ex:
            main(["diagnose", *args, "--json", "--report", str(tmp_path / "bad")])
        assert ex.value.code == 2
        captured = capsys.readouterr()
        assert expected in captured.err and captured.out == ""
        assert not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_five_in_four_out_30_s_at_1_khz_in_under_20_s(tmp_path):
    """Timed as the CLI in a fresh process (one BLAS thread, as the command sets): its CPU seconds,
    which on an otherwise idle 2-core machine are its wall time, and immune to other jobs on a runner."""
    import resource
    import subprocess
    import sys

    m, _ = make_record("tone", n_in=5, n_out=4, seed=9, seconds=30.0)
    data = tmp_path / "rec.npz"
    save_measurement(data, {n: m.inputs[:, i] for i, n in enumerate(m.input_names)},
                     {n: m.outputs[:, i] for i, n in enumerate(m.output_names)}, m.fs_hz)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run([sys.executable, "-m", "bench.cli", "diagnose", str(data), "--json"],
                         capture_output=True, text=True, check=True, cwd=Path(__file__).resolve().parents[1])
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    assert json.loads(out.stdout)["effects"] and cpu_s < 20.0, cpu_s
