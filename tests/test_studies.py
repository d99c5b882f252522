"""The studies of issue 8: batched perturbed members give the same numbers as evaluating each member on
its own and are split into ordinary, cached, resumable cell records; the robustness page reports median,
worst case and enhancement rate as defined; the sim-to-real page sets the paper's quoted rows beside
measured emulated experiments; bad study suites are refused before anything runs."""
from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from bench.evaluate import evaluate
from bench.runner import run_suite
from bench.studies import (ENHANCEMENT_TOL_PCT, PAPER_ODE_55HZ, member_numbers, secondary_path_error,
                           summarise, write_study)
from bench.suite import load_suite
from plants.errors import BadInput


def write(tmp_path, text: str, name: str = "s.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text).lstrip("\n"))
    return p


BATCHED = """
evaluation: {seconds: 1, warmup: 0.5}
grids:
  - controllers: [none, fxlms]
    plants: [{perturbed: medium, members: 3, first: 4, batch: true}]
    scenarios: [sim1]
leaderboard:
  page: robustness.md
  results: robustness.json
  study: robustness
"""


@pytest.fixture(scope="module")
def batched_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("batched")
    suite = load_suite(write(tmp, BATCHED))
    run = run_suite(suite, tmp / "out", jobs=1, progress=False)
    return {"tmp": tmp, "suite": suite, "run": run}


# ---------------------------------------------------------------- batched members

def test_a_batched_tier_becomes_one_cell_per_member_with_the_member_as_exciter_seed(tmp_path):
    s = load_suite(write(tmp_path, BATCHED))
    assert [(c.plant, c.seed) for c in s.cells if c.label == "none"] == [
        ("perturbed:medium:4", 4), ("perturbed:medium:5", 5), ("perturbed:medium:6", 6)]
    assert {c.batch.as_dict()["first"] for c in s.cells} == {4} and {c.batch.size for c in s.cells} == {3}
    assert all(c.describe()["batch"] == {"tier": "medium", "first": 4, "size": 3} for c in s.cells)


def test_batch_n_splits_the_members_into_runs_of_at_most_n(tmp_path):
    s = load_suite(write(tmp_path, BATCHED.replace("batch: true", "batch: 2")))
    assert [(c.batch.first, c.batch.size) for c in s.cells if c.label == "none"] == [(4, 2), (4, 2), (6, 1)]


def test_batched_member_records_equal_evaluating_each_member_alone(batched_run):
    run = batched_run["run"]
    assert run.count("ok") == 6 and run.ran == 6
    for rec in run.records:
        c = rec["cell"]
        alone = evaluate(c["controller"]["name"], plant=c["plant"], scenario="sim1", seconds=1, warmup=0.5,
                         seed=c["seed"]).results[0]
        got = rec["result"]
        assert got["plant"] == c["plant"] and got["seed"] == c["seed"]
        # fxlms forms its filtered references by one float32 product per sample: a batch of 3 and a batch
        # of 1 round that product differently (BLAS blocking), ~1e-9 relative in the scores
        np.testing.assert_allclose(got["rms"]["controlled"], alone["rms"]["controlled"], rtol=1e-7)
        np.testing.assert_allclose([p["reduction_pct"] for p in got["psd_peaks"]],
                                   [p["reduction_pct"] for p in alone["psd_peaks"]], rtol=1e-6, atol=1e-7)
        assert rec["batch_wall_s"] >= rec["wall_s"] > 0


def test_batched_members_are_written_as_ordinary_records_and_a_rerun_is_cached(batched_run):
    tmp, suite = batched_run["tmp"], batched_run["suite"]
    files = sorted((tmp / "out" / "cells").glob("*.json"))
    assert len(files) == 6 and len(list((tmp / "out" / "cells").glob("*.psd.npz"))) == 6
    rec = json.loads(files[0].read_text())
    assert rec["status"] == "ok" and {"rms", "psd_peaks", "stable"} <= set(rec["result"])
    again = run_suite(suite, tmp / "out", jobs=2, progress=False)
    assert again.ran == 0 and again.cached == 6


def test_a_batched_run_missing_one_member_is_repeated_whole_with_identical_numbers(batched_run, tmp_path):
    import shutil

    src = batched_run["tmp"] / "out"
    out = tmp_path / "out"
    shutil.copytree(src, out)
    victim = next(f for f in sorted((out / "cells").glob("fxlms__*.json")))
    before = json.loads(victim.read_text())["result"]
    victim.unlink()                         # as if the run had been killed while this member was written
    again = run_suite(batched_run["suite"], out, jobs=1, progress=False)
    assert again.ran == 3 and again.cached == 3   # the fxlms run (3 members) again, the none run cached
    assert json.loads(victim.read_text())["result"] == before


def test_per_member_cells_still_run_one_evaluation_each(tmp_path):
    s = load_suite(write(tmp_path, BATCHED.replace(", batch: true", "")))
    assert all(c.batch is None for c in s.cells) and {c.seed for c in s.cells} == {0}
    assert "batch" not in s.cells[0].describe()


def test_the_robustness_suite_batches_32_fixed_members_per_tier_under_three_scenarios():
    s = load_suite("robustness")
    assert set(s.scenarios) == {"sim1", "exp2", "noise"} and s.leaderboard.study == "robustness"
    for tier in ("easy", "medium", "hard"):
        cells = [c for c in s.cells if c.plant.startswith(f"perturbed:{tier}:")]
        assert {c.batch.as_dict()["size"] for c in cells} == {32}
        assert {c.seed for c in cells} == set(range(32))


# ---------------------------------------------------------------- robustness numbers

def _result(rms_red, peak_red, stable=True):
    return {"rms": {"reduction_pct": list(rms_red)},
            "psd_peaks": [{"sensor": s, "freq_hz": 55.0, "reduction_pct": peak_red} for s in (1, 2, 3, 4)],
            "actuator_max_abs_v": 0.1, "stable": stable}


def test_enhancement_means_any_sensor_or_the_worst_peak_worse_beyond_the_tolerance_or_unbounded():
    assert not member_numbers(_result([0.0, -2e-14, 0.0, 0.0], 0.0))["enhanced"]   # `none`'s rounding
    assert member_numbers(_result([50, 50, 50, -2 * ENHANCEMENT_TOL_PCT], 60))["enhanced"]
    assert member_numbers(_result([50] * 4, -2 * ENHANCEMENT_TOL_PCT))["enhanced"]
    assert member_numbers(_result([90] * 4, 90, stable=False))["enhanced"]
    assert not member_numbers(_result([50] * 4, 60))["enhanced"]


def test_an_unbounded_member_is_the_worst_case_and_counts_in_the_median():
    good = [member_numbers(_result([v] * 4, v)) for v in (10, 20, 30)]
    bad = member_numbers(_result([99] * 4, 99, stable=False))
    s = summarise(good + [bad])
    assert s["worst_peak_pct"] is None and s["unbounded"] == 1
    assert s["median_peak_pct"] == pytest.approx(15.0)          # median of (-inf, 10, 20, 30)
    assert s["enhancement_rate"] == 0.25
    assert summarise(good)["worst_rms_pct"] == 10.0 and summarise(good)["median_rms_pct"] == 20.0


def test_path_error_is_zero_for_the_nominal_plant_and_grows_with_the_tier():
    assert secondary_path_error("fir") == 0.0
    mean = {t: np.mean([secondary_path_error(f"perturbed:{t}:{k}") for k in range(6)]) for t in ("easy", "medium", "hard")}
    assert 0 < mean["easy"] < mean["medium"] < mean["hard"]


def test_the_robustness_page_has_the_enhancement_table_the_tier_tables_and_the_figure(batched_run, tmp_path):
    paths = write_study(batched_run["run"], tmp_path / "lb", "avcbench bench s.yaml", commit="abc1234")
    md = (tmp_path / "lb" / "robustness.md").read_text()
    assert "## Enhancement rate (all scenarios pooled)" in md and "### `perturbed:medium` / `sim1`" in md
    assert "(members 4..6)" in md and "Generated by `avcbench bench s.yaml` at commit `abc1234`" in md
    doc = json.loads((tmp_path / "lb" / "robustness.json").read_text())
    row = doc["results"]["none"]["perturbed:medium"]["sim1"]
    assert row["n"] == 3 and row["enhancement_rate"] == 0.0
    assert all(m["path_error"] > 0 for m in row["members"])
    png = [p for p in paths if str(p).endswith(".png")]
    assert png and png[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------- sim-to-real

SIM2REAL = """
evaluation: {seconds: 1, warmup: 0.5}
define:
  fxlms@ode: {controller: fxlms, model: ode}
  fxlms@ode-corrected: {controller: fxlms, model: ode-corrected}
grids:
  - controllers: [none, fxlms, ddpg]
    plants: [rig]
    scenarios: [sim1]
  - controllers: [fxlms, fxlms@ode, fxlms@ode-corrected]
    plants: [rig]
    scenarios: ["tones:55"]
  - controllers: [fxlms]
    plants: [rig]
    scenarios: [sim1]
    sim_vs_experiment: fir
leaderboard:
  page: sim2real.md
  results: sim2real.json
  psd: [{plant: rig, scenario: sim1}]
  study: sim2real
"""


@pytest.fixture(scope="module")
def sim2real_page(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("s2r")
    suite = load_suite(write(tmp, SIM2REAL))
    run = run_suite(suite, tmp / "out", jobs=2, progress=False)
    write_study(run, tmp / "lb", "avcbench bench s.yaml", commit="abc1234")
    return {"run": run, "md": (tmp / "lb" / "sim2real.md").read_text(),
            "doc": json.loads((tmp / "lb" / "sim2real.json").read_text())}


def test_sim_vs_experiment_cells_record_the_nmse_of_sensors_and_actuators(sim2real_page):
    recs = [r for r in sim2real_page["run"].records if r["cell"].get("sim_vs_experiment")]
    assert len(recs) == 1 and recs[0]["status"] == "ok"
    sv = recs[0]["sim_vs_experiment"]
    assert sv["sim_plant"] == "fir" and len(sv["sensor_nmse"]) == 4 and len(sv["actuator_nmse"]) == 4
    assert all(v > 0 for v in sv["sensor_nmse"])     # the rig is not the fir model
    assert recs[0]["result"]["kind"] == "emulated experiment"


def test_the_sim2real_page_sets_quoted_paper_rows_beside_measured_emulated_experiments(sim2real_page):
    md, doc = sim2real_page["md"], sim2real_page["doc"]
    assert "DDPG (paper) | quoted | 66.3 | 39.2 | 63.8 | 45.5 | 47.5 |" in md           # Experiment #1
    assert "quoted | " + " | ".join(f"{v:.1f}" for v in PAPER_ODE_55HZ["rms_reduction_pct"]) in md
    assert "| `fxlms@ode` | `ode` | measured (emulated experiment) |" in md
    assert "## (d) Simulation (`fir`) vs emulated experiment (`rig`)" in md and "| 14 | 17 | 15 | 19 |" in md
    if "ddpg" in doc["unavailable"]:                 # no shipped policy file: an unavailable cell, listed
        assert "- `ddpg`: no shipped policy" in md
    else:
        assert "| `ddpg` | measured (emulated experiment) |" in md
    assert doc["paper"]["quoted_not_measured"] is True
    rec = {r["controller"]: r for r in doc["recovery"]}
    assert rec["fxlms"]["scenario"] == "tones:55" and rec["fxlms"]["fir_worst_peak_pct"] is not None
    assert {e["design_model"] for e in doc["rows"]["tones:55"]} == {"fir", "ode", "ode-corrected"}


def test_a_named_variant_is_its_own_row_in_the_recovery_table():
    """``lqg-sc@ode-corrected`` is compared with ``lqg-sc`` (designed on fir), not with ``lqg``."""
    from bench.studies import base_name

    def cell(label, name, model=None, train=None):
        return {"controller": {"label": label, "name": name, "model": model, "train": train},
                "evaluation": {"model": "fir"}}

    assert base_name(cell("lqg", "lqg")) == "lqg"
    assert base_name(cell("lqg@ode", "lqg", "ode")) == "lqg"
    assert base_name(cell("lqg-sc", "lqg")) == "lqg-sc"
    assert base_name(cell("lqg-sc@ode-corrected", "lqg", "ode-corrected")) == "lqg-sc"
    assert base_name(cell("ddpg-sc@fir", "ddpg", train={"agent": "ddpg", "plant": "fir"})) == "ddpg-sc"
    assert base_name(cell("mine", "ddpg", train={"agent": "ddpg", "plant": "ode"})) == "mine"


def test_the_shipped_sim2real_suite_covers_the_four_parts():
    s = load_suite("sim2real")
    models = {(c.controller.model or c.evaluation.model) for c in s.cells}
    assert {"fir", "ode", "ode-corrected"} <= models and set(s.plants) == {"rig"}
    assert {"sim1", "exp2", "exp3", "tones:55"} <= set(s.scenarios)
    assert any(c.compare == "fir" for c in s.cells) and s.leaderboard.study == "sim2real"


# ---------------------------------------------------------------- bad input

def refused(path, line: int, *words):
    with pytest.raises(BadInput) as exc:
        load_suite(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}:{line}:"), msg
    for w in words:
        assert w in msg, msg


def test_a_tier_that_does_not_exist_is_refused_for_batched_members(tmp_path):
    refused(write(tmp_path, BATCHED.replace("perturbed: medium", "perturbed: extreme")), 4,
            "unknown perturbation tier 'extreme'")


@pytest.mark.parametrize("entry,words", [
    ("{perturbed: medium, members: [1, 2, 4], batch: true}", ["consecutive"]),
    ("{perturbed: medium, members: 0, batch: true}", ["members must be an integer >= 1"]),
    ("{perturbed: medium, members: 3, first: -1, batch: true}", ["first must be an integer >= 0"]),
    ("{perturbed: medium, members: 3, batch: 0}", ["batch"]),
    ("{perturbed: medium, members: [1, -2], batch: true}", ["member seed"]),
    ("{perturbed: medium, members: 3, bacth: true}", ["unknown key 'bacth'", "did you mean 'batch'"]),
])
def test_bad_member_seed_lists_are_refused(tmp_path, entry, words):
    p = write(tmp_path, BATCHED.replace("{perturbed: medium, members: 3, first: 4, batch: true}", entry))
    refused(p, 4, *words)


def test_seeds_beside_batched_members_are_refused(tmp_path):
    p = write(tmp_path, BATCHED.replace("    scenarios: [sim1]\n", "    scenarios: [sim1]\n    seeds: [0, 1]\n"))
    refused(p, 6, "batched perturbed members", "exciter seed")


def test_an_unknown_study_is_refused(tmp_path):
    refused(write(tmp_path, BATCHED.replace("study: robustness", "study: robustnes")), 9, "unknown study 'robustnes'")


def test_sim_vs_experiment_off_the_rig_or_against_the_rig_is_refused(tmp_path):
    base = SIM2REAL.split("leaderboard:")[0]
    refused(write(tmp_path, base.replace("sim_vs_experiment: fir", "sim_vs_experiment: rig")), 15, "one model plant")
    refused(write(tmp_path, base.replace("  - controllers: [fxlms]\n    plants: [rig]",
                                         "  - controllers: [fxlms]\n    plants: [fir]"), "b.yaml"), 13, "plants: [rig]")


def test_a_study_whose_training_budget_is_zero_is_refused_before_anything_runs(tmp_path, capsys):
    from bench.cli import main

    p = write(tmp_path, """
        define:
          ddpg@ode: {train: {agent: ddpg, plant: ode, steps: 0, seeds: [0, 1, 2]}}
        grids:
          - {controllers: [none, ddpg@ode], plants: [rig], scenarios: ["tones:55"]}
        leaderboard: {study: sim2real}
        """)
    with pytest.raises(SystemExit) as exc:
        main(["bench", str(p), "--out", str(tmp_path / "out"), "--leaderboard", str(tmp_path / "lb")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"{p}:2:" in err and "training budget" in err
    assert not (tmp_path / "out").exists() and not (tmp_path / "lb").exists()
