"""`avcbench perf` runs end to end at tiny sizes and reports every figure it promises (a smoke test:
no timing is asserted, the figures depend on the machine and its load)."""
import json
import math
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def positive(v):
    return isinstance(v, float) and math.isfinite(v) and v > 0


def test_run_perf_reports_the_contract_keys_with_positive_rates():
    from bench.perf import format_report, run_perf

    rep = run_perf(plant_batches=(1, 64), env_batches=(1,), rig_batches=(2,), per_row_batches=(8,), memory_batch=16,
                   seconds=0.02, repeats=1, identify_seconds=2.0, evaluate=False, loop_models=("fir",),
                   controllers=("none",))   # all seven: 30 s of B = 64 each, ~45 s on the 2-core VM
    timing = rep["controller_timing"]["none"]
    assert positive(timing["closed_loop_s"]) and timing["evaluate_s"] >= timing["closed_loop_s"]
    step = rep["actor_step"]["1"]
    assert positive(step["controller_us"]) and positive(step["forward_us"]) and step["identical"]
    assert set(rep["plant_steps_per_s"]) == {"1", "64"}
    for key in ("plant_steps_per_s", "plant_steps_per_cpu_s", "plant_steps_per_s_float64", "fir_per_row_steps_per_s",
                "rig_steps_per_s"):
        assert all(positive(v) for v in rep[key].values()), key
    env = rep["env_steps_per_s"]["1"]
    assert positive(env) or (env is None and rep["env_error"]), "a rate, or null with the reason"
    assert positive(rep["gym_env_steps_per_s"]) and positive(rep["identify_ls_60s_s"])
    assert rep["identify_ls_60s_worst_nmse"] < 1e-3, "the timed identification really identified the plant"
    assert all(positive(v) for v in rep["peak_memory_mb_b16"].values())
    assert rep["machine"]["cpus"] >= 1
    chk = rep["loop_check"]["fir"]
    assert chk["agree"] and chk["loop_states"] == 396 and positive(chk["eigenvalues_s"]) and positive(chk["pole_count_s"])
    json.dumps(rep, allow_nan=False)
    assert "fir plant steps/s" in format_report(rep)


def test_perf_command_prints_one_json_document():
    from click.testing import CliRunner

    from bench.commands.perf import command

    res = CliRunner().invoke(command, ["--quick", "--json", "--no-cli"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)  # progress went to stderr
    assert set(rep["plant_steps_per_s"]) <= {"1", "64", "1024", "8192"} and rep["plant_steps_per_s"]
    assert "env_steps_per_s" in rep


def test_perf_refuses_bad_options():
    out = subprocess.run([sys.executable, "-m", "bench.cli", "perf", "--repeats", "0"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "--repeats" in out.stderr


def test_perf_times_each_controller_closed_loop_inside_its_whole_evaluation():
    from bench.perf import controller_timing

    rep = controller_timing(("none", "fxlms"), batch=2, seconds=0.5, repeats=1)
    assert set(rep["controller_timing"]) == {"none", "fxlms"}
    for v in rep["controller_timing"].values():
        assert 0 < v["closed_loop_s"] < v["evaluate_s"]
    assert "B=2" in rep["controller_timing_setup"]
