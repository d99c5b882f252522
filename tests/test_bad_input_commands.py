"""Bad input to identify, diagnose, export, bench, perf, demo, train and evaluate: exit status 2, one line
``avcbench: error: ...`` naming what is wrong, no traceback, nothing written; huge sizes are refused
with their bound before anything is allocated."""
from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.mlp import FORMAT, ActorMLP
from bench.cli import main as cli_main

REPO = Path(__file__).resolve().parent.parent
RIG = [REPO / "plants" / "data" / f"rig_x{i}.npz" for i in range(5)]
TINY_SUITE = "evaluation: {seconds: 0.2, warmup: 0}\ncontrollers: [none]\nplants: [fir]\nscenarios: [sim1]\n"


def refused(capsys, needle: str, *args, alone: bool = True) -> str:
    """Run ``avcbench ARGS`` in this process; assert exit 2 and one error line holding ``needle``."""
    try:
        cli_main([str(a) for a in args])
        code = 0
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert "Traceback" not in err, err
    assert [line for line in lines if line.startswith("avcbench: error: ")] == lines[-1:], err
    assert needle in lines[-1], err
    if alone:   # no progress line before the refusal
        assert len(lines) == 1, err
    return lines[-1]


@pytest.fixture
def a_file(tmp_path) -> Path:
    """A plain file, so that FILE/sub is a path where no folder can be made."""
    f = tmp_path / "a_file"
    f.write_text("x\n")
    return f


def write_csv(path: Path, x, d, fs_hz: float = 1000.0) -> Path:
    t = np.arange(len(x)) / fs_hz
    np.savetxt(path, np.column_stack([t, x, d]), delimiter=",", header="t,x0,d1", comments="", fmt="%.9g")
    return path


def long_record(path: Path, samples: int = 1_000_000, all_inputs: bool = False) -> Path:
    """A long record (periodic, so the compressed file stays small): x0 drives d1 (.. d4)."""
    x = np.tile(np.random.default_rng(0).standard_normal(1000), samples // 1000).astype(np.float32)
    cols = {"x0": x, "d1": np.roll(x, 1)}
    if all_inputs:
        cols.update({f"x{i}": np.zeros_like(x) for i in range(1, 5)})
        cols.update({f"d{j}": np.roll(x, j) for j in range(2, 5)})
    np.savez_compressed(path, fs=np.float64(1000.0), **cols)
    return path


def write_suite(tmp_path: Path, text: str | bytes, name: str = "s.yaml") -> list[str]:
    """SUITE --out --leaderboard, all under tmp_path (never the committed leaderboard)."""
    path = tmp_path / name
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    return [str(path), "--out", str(tmp_path / "out"), "--leaderboard", str(tmp_path / "lb"), "--jobs", "1"]


# ---------------------------------------------------------------------------------------------- identify

def test_identify_refuses_an_out_path_below_a_file(capsys, a_file):
    refused(capsys, f"--out {a_file / 'plant.npz'}: cannot write it ({a_file} is a file", "identify",
            "--out", a_file / "plant.npz")


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into read-only folders")
def test_identify_refuses_a_read_only_out_folder(capsys, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        refused(capsys, "cannot write", "identify", "--out", ro / "plant.npz")
    finally:
        ro.chmod(0o700)
    assert list(ro.iterdir()) == []


@pytest.mark.parametrize("args, needle", [
    (["--method", "lms", "--mu", "-1"], "--mu must be a finite step size > 0, got -1.0"),
    (["--method", "nlms", "--mu", "nan"], "--mu must be a finite step size > 0, got nan"),
    (["--method", "nlms", "--mu", "0"], "--mu must be a finite step size > 0"),
    (["--mu", "0.1"], "--mu applies to --method lms or nlms, not ridge"),
    (["--method", "ls", "--epochs", "2"], "--epochs applies to --method lms or nlms, not ls"),
    (["--method", "lms", "--epochs", "100000"], "'--epochs': 100000 is not in the range"),
])
def test_identify_refuses_bad_step_sizes_and_epochs(capsys, args, needle):
    refused(capsys, needle, "identify", *args)


def test_identify_refuses_records_of_different_sampling_rates(capsys, tmp_path):
    z = dict(np.load(RIG[1]))
    z["fs"] = np.float64(2000.0)
    np.savez(tmp_path / "rig_x1_2k.npz", **z)
    refused(capsys, "different sampling rates (1000, 2000 Hz)", "identify", RIG[0], tmp_path / "rig_x1_2k.npz",
            *RIG[2:])


def test_identify_refuses_a_diverging_lms_and_writes_no_plant(capsys, tmp_path):
    out = tmp_path / "plant.npz"
    refused(capsys, "the lms update diverged", "identify", "--method", "lms", "--mu", "1", "--epochs", "1",
            "--out", out)
    assert not out.exists()


def test_identify_refuses_a_regressor_matrix_beyond_its_bound_before_allocating(capsys, tmp_path):
    rec = long_record(tmp_path / "long.npz", all_inputs=True)
    refused(capsys, "--taps 600 on 1000000 samples x 1 input(s) needs a 4.5 GiB regressor matrix; at most 4 GiB",
            "identify", rec, "--taps", "600")


# ---------------------------------------------------------------------------------------------- diagnose

@pytest.mark.parametrize("which, needle", [("x", "every input column is constant: nothing to fit"),
                                           ("d", "output column 'd1' is constant (0)")])
def test_diagnose_refuses_a_constant_column(capsys, tmp_path, which, needle):
    x = np.random.default_rng(0).standard_normal(3000)
    d = np.convolve(x, [0.5, 0.2])[:3000]
    data = write_csv(tmp_path / "m.csv", 0 * x if which == "x" else x, 0 * d if which == "d" else d)
    refused(capsys, needle, "diagnose", data)


def test_diagnose_accepts_a_record_with_an_undriven_input(tmp_path):
    """A single-input record of the 5-input rig (plants/data/rig_x1.npz) has four zero inputs: not refused."""
    x = np.random.default_rng(0).standard_normal(3000)
    t = np.arange(3000) / 1000.0
    data = tmp_path / "m.csv"
    np.savetxt(data, np.column_stack([t, x, 0 * x, np.convolve(x, [0.5, 0.2])[:3000]]), delimiter=",",
               header="t,x0,x1,d1", comments="", fmt="%.9g")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)   # its coherence is 0 where it has no power, not NaN
        try:
            cli_main(["diagnose", str(data), "--json"])
            code = 0
        except SystemExit as exc:
            code = exc.code
    assert code in (0, None)


def test_diagnose_refuses_regressors_beyond_their_bound_before_allocating(capsys, tmp_path):
    rec = long_record(tmp_path / "long.npz")
    refused(capsys, "--taps 600 on 1000000 samples needs 4.5 GiB of regressor columns per input; at most 4 GiB",
            "diagnose", rec, "--taps", "600")


def test_diagnose_refuses_a_report_folder_below_a_file(capsys, tmp_path, a_file):
    x = np.random.default_rng(0).standard_normal(3000)
    data = write_csv(tmp_path / "m.csv", x, np.convolve(x, [0.5, 0.2])[:3000])
    refused(capsys, f"--report {a_file / 'rep'}: cannot write it ({a_file} is a file, not a folder)", "diagnose",
            data, "--report", a_file / "rep")


# ---------------------------------------------------------------------------------------------- export

def actor_payload(**over) -> dict:
    sd = ActorMLP(hidden=(16,)).state_dict()
    return {"format": FORMAT, "agent": "x", "obs_dim": 200, "act_dim": 4, "hidden": [16], "activation": "tanh",
            "obs_scale": 1.0, "action_scale_v": 2.0, "state_dict": sd, "provenance": {}, **over}


@pytest.mark.parametrize("args, needle", [
    (["ddpg", "--steps", "1000000000000"], "--steps 1000000000000: at most 1,000,000 closed-loop steps"),
    (["ddpg", "--steps", "-5"], "--steps -5: at least 1000"),
    (["ddpg", "--seed", "-1"], "--seed must be >= 0, got -1"),
    (["fxlms", "--seed", "-1"], "--seed must be >= 0, got -1"),
])
def test_export_refuses_bad_options_before_any_work(capsys, tmp_path, args, needle):
    refused(capsys, needle, "export", *args, "--out", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_export_refuses_an_empty_actor_file(capsys, tmp_path):
    (tmp_path / "empty.pt").write_bytes(b"")
    refused(capsys, "empty.pt: not a readable actor file (EOFError)", "export", tmp_path / "empty.pt",
            "--out", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_export_refuses_an_actor_file_declaring_huge_layers_before_allocating(capsys, tmp_path):
    path = tmp_path / "huge.pt"
    torch.save(actor_payload(hidden=[10**8]), path)   # 80 GB of float32 weights if it were built
    refused(capsys, "declared 200 -> 100000000, stored weight (16, 200)", "export", path, "--out", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_export_refuses_an_out_folder_below_a_file(capsys, tmp_path, a_file):
    torch.save(actor_payload(), tmp_path / "small.pt")
    # refused before the closed-loop recording (no progress line), not after it
    refused(capsys, f"--out {a_file / 'out'}: cannot write it ({a_file} is a file, not a folder)", "export",
            tmp_path / "small.pt", "--steps", "1000", "--out", a_file / "out")


# ---------------------------------------------------------------------------------------------- bench

@pytest.mark.parametrize("text, needle", [
    (b"\x00\x01garbage: [\n", "s.yaml:1: not valid YAML (character #x0000"),
    (b"\xff\xfe bad: [1]\n", "not UTF-8 text (byte 0"),
    (TINY_SUITE + "seeds: {count: 1000000000000}\n", "s.yaml:5: seeds.count must be at most 100,000"),
    ("controllers: [none]\nplants: [{perturbed: medium, members: 1000000000000}]\nscenarios: [sim1]\n",
     "members must be at most 100,000"),
    (TINY_SUITE.replace("seconds: 0.2", "seconds: 1.0e+12"), "evaluation.warmup + evaluation.seconds must be at most 36,000 s of plant time"),
    ("evaluation: {seconds: 1000, warmup: 0}\ncontrollers: [none]\n"
     "plants: [{perturbed: hard, members: 64, batch: true}]\nscenarios: [sim1]\n", "members per batched run x (evaluation.warmup + evaluation.seconds) must be at most 36,000 s of plant time (both runs are kept in memory), got 64 x 1000 s"),
    ("name: ../../x\n" + TINY_SUITE, "s.yaml:1: name '../../x' must be a plain name"),
    (TINY_SUITE + "floors:\n  - {controller: none, plant: fir, scenario: sim1, metric: worst_peak_pct, min: .nan}\n",
     "s.yaml:6: floor min must be a finite number, got nan"),
])
def test_bench_refuses_bad_suites_before_anything_runs(capsys, tmp_path, text, needle):
    refused(capsys, needle, "bench", *write_suite(tmp_path, text))
    assert not (tmp_path / "out").exists() and not (tmp_path / "lb").exists()


def test_bench_refuses_damaged_plant_and_actor_files_named_by_a_suite(capsys, tmp_path):
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 truncated")
    (tmp_path / "bad.pt").write_bytes(b"junk")
    plant = TINY_SUITE.replace("plants: [fir]", f'plants: ["fir:{tmp_path / "bad.npz"}"]')
    refused(capsys, "s.yaml:3: plant 'fir:", "bench", *write_suite(tmp_path, plant))
    model = TINY_SUITE.replace("warmup: 0}", f'warmup: 0, model: "fir:{tmp_path / "bad.npz"}"}}')
    refused(capsys, "bad.npz: not a readable plant file", "bench", *write_suite(tmp_path, model))
    actor = TINY_SUITE.replace("controllers: [none]", f"controllers: [{tmp_path / 'bad.pt'}]")
    refused(capsys, "s.yaml:2: " + str(tmp_path / "bad.pt") + ": not a readable actor file",
            "bench", *write_suite(tmp_path, actor))
    assert not (tmp_path / "out").exists()


def test_bench_refuses_bad_options_and_unwritable_places_before_the_run(capsys, tmp_path, a_file):
    args = write_suite(tmp_path, TINY_SUITE)
    refused(capsys, "--jobs 100000: the local backend runs at most 256 worker processes", "bench", *args,
            "--jobs", "100000")
    refused(capsys, f"--out {a_file / 'out'}: cannot create the folder", "bench", args[0], "--out",
            a_file / "out", "--leaderboard", tmp_path / "lb")
    refused(capsys, f"--leaderboard {a_file / 'lb'}: cannot create the folder", "bench", args[0], "--out",
            tmp_path / "out", "--leaderboard", a_file / "lb")
    refused(capsys, f"--rerun {a_file / 'rr'}: cannot create the folder", "bench", *args, "--rerun", a_file / "rr")
    refused(capsys, "results.json does not exist", "bench", *args, "--check")   # no committed leaderboard in lb
    assert not (tmp_path / "out" / "cells").exists()


# ---------------------------------------------------------------------------------------------- perf, demo

@pytest.mark.parametrize("args, needle", [
    (["--seconds", "inf"], "--seconds must be > 0 and at most 60, got inf"),
    (["--seconds", "-1"], "--seconds must be > 0"),
    (["--repeats", "1000000000"], "--repeats must be >= 1 and at most 100"),
])
def test_perf_refuses_unbounded_runs(capsys, args, needle):
    refused(capsys, needle, "perf", "--quick", "--no-cli", *args)


@pytest.mark.parametrize("args, needle", [
    (["--seconds", "-1"], "--seconds must be > 0, got -1.0"),
    (["--seconds", "nan"], "--seconds must be > 0, got nan"),
    (["--warmup", "nan"], "--warmup must be >= 0, got nan"),
    (["--seconds", "1e9"], "--warmup + --seconds must be at most 36,000 s of plant time"),
])
def test_demo_refuses_bad_durations_before_any_work(capsys, tmp_path, args, needle):
    refused(capsys, needle, "demo", "--no-plots", "--out", tmp_path / "demo", *args)
    assert not (tmp_path / "demo").exists()


def test_demo_refuses_an_out_folder_below_a_file(capsys, a_file):
    refused(capsys, f"--out {a_file / 'demo'}: cannot create the folder", "demo", "--out", a_file / "demo")


# ------------------------------------------------------------------------------- train and evaluate

@pytest.mark.parametrize("option", ["--out", "--rerun"])
def test_train_refuses_an_unwritable_place_before_training(capsys, tmp_path, a_file, option):
    """Refused before the first plant-step, not after a run of minutes: no progress line, no checkpoint."""
    where = a_file / ("x.ckpt" if option == "--out" else "x.rrd")
    args = ["train", "ddpg", "--steps", "500", "--quiet", "--out", tmp_path / "run.ckpt", option, where]
    refused(capsys, f"{option} {where}: cannot write it ({a_file} is a file, not a folder)", *args)
    assert list(tmp_path.iterdir()) == [a_file]


@pytest.mark.parametrize("option, name", [("--plot", "figs"), ("--rerun", "x.rrd")])
def test_evaluate_refuses_an_unwritable_place_before_the_run(capsys, a_file, option, name):
    refused(capsys, f"{option} {a_file / name}: cannot write it", "evaluate", "none", "--seconds", "0.5",
            option, a_file / name)


def test_the_writability_probe_leaves_nothing_behind(tmp_path):
    from plants.errors import BadInput
    from plants.fileio import check_writable

    check_writable(tmp_path / "new" / "deeper", "--out", folder=True)
    check_writable(tmp_path / "new" / "plant.npz", "--out")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(BadInput, match="is a folder, not a file"):
        check_writable(tmp_path, "--out")


# ---------------------------------------------------------------------------------------------- end to end

@pytest.mark.parametrize("args, needle", [
    (["identify", "--method", "nlms", "--mu", "50", "--epochs", "1"], "the nlms update diverged"),
    (["perf", "--seconds", "inf"], "--seconds must be > 0 and at most 60"),
])
def test_the_console_prints_one_line_and_no_warnings(args, needle):
    proc = subprocess.run([sys.executable, "-m", "bench.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("avcbench: error: ") and needle in proc.stderr, \
        proc.stderr
