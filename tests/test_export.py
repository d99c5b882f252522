"""avcbench export: the generated C kernel equals PyTorch (and the Python linear references) within
1e-5 V, builds warning-free at -O0/-O2/-O3 and under sanitizers, allocates nothing, refuses bad input,
and is deterministic."""
from __future__ import annotations

import filecmp
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.signal as sig
import torch

from agents.mlp import ActorMLP, save_actor
from bench.cli import main as cli_main
from deploy import export as dexport
from deploy import mlp_c
from deploy.linear_c import export_fir_bank, export_state_space

pytestmark = pytest.mark.skipif(shutil.which("make") is None or shutil.which("cc") is None,
                                reason="needs make and a C compiler")
TOL_V = 1e-5


def run_cli(*args: str) -> int:
    try:
        cli_main(list(args))
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


def make(folder: Path, *targets: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(["make", "-s", "-C", str(folder), *targets], capture_output=True, text=True, timeout=300)
    if check:
        assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def errors_reported(stdout: str) -> list[float]:
    return [float(m) for m in re.findall(r"^max_abs_err_v=(\S+)", stdout, re.M)]


def native_has_avx2() -> bool:
    """Whether ``cc -march=native`` builds the kernel's AVX2 + FMA path on this machine."""
    proc = subprocess.run(["cc", "-march=native", "-dM", "-E", "-"], input="", capture_output=True, text=True)
    return proc.returncode == 0 and "__AVX2__" in proc.stdout and "__FMA__" in proc.stdout


def tanh_ulp_reported(stdout: str) -> list[float]:
    return [float(m) for m in re.findall(r"^tanh_max_ulp=(\S+)", stdout, re.M)]


def actor_file(folder: Path, hidden, seed: int, name: str) -> Path:
    torch.manual_seed(seed)
    path = folder / f"{name}.pt"
    save_actor(path, ActorMLP(hidden=hidden, obs_scale=20.0), "ddpg", {"command": "test", "seed": seed})
    return path


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("export")


@pytest.fixture(scope="module")
def small(work) -> Path:
    """A small actor (200 -> 16 -> 16 -> 4) exported through the command line with 10,000 steps."""
    out = work / "small"
    assert run_cli("export", str(actor_file(work, (16, 16), 1, "small")), "--out", str(out)) == 0
    return out


def test_small_actor_equals_pytorch_at_O0_O2_and_native(small):
    proc = make(small, "test")
    errs = errors_reported(proc.stdout)
    assert len(errs) == 3 and max(errs) <= TOL_V, proc.stdout
    assert proc.stdout.count("checks=passed") == 3  # includes the NaN/inf, reentrancy and NULL checks
    if native_has_avx2():  # the native build runs the AVX2 path with the vector tanh, whose error is asserted
        assert "simd=avx2 tanh=vector" in proc.stdout and "specials=passed" in proc.stdout
        assert len(tanh_ulp_reported(proc.stdout)) == 1 and tanh_ulp_reported(proc.stdout)[0] <= 2.0
    manifest = json.loads((small / "manifest.json").read_text())
    assert manifest["vector_steps"] == 10_000 and manifest["vector_drive_rms_v"] > 1e-2  # not a trivial signal


def test_paper_sized_actor_equals_pytorch(work):
    """The paper-sized network, -O2 build only (the small actor covers -O0, -O3 and the sanitizers)."""
    out = work / "paper"
    manifest = dexport.export_controller(str(actor_file(work, (200, 200, 200), 2, "paper")), out)
    assert manifest["weights_bytes"] == 485_616 and manifest["macs_per_step"] == 120_800
    make(out, "build/test_O2")
    run = subprocess.run([str(out / "build" / "test_O2"), "O2"], capture_output=True, text=True, timeout=300)
    errs = errors_reported(run.stdout)
    assert run.returncode == 0 and len(errs) == 1 and errs[0] <= TOL_V, run.stdout + run.stderr


def test_sanitizer_build_passes(small, tmp_path):
    probe = tmp_path / "p.c"
    probe.write_text("int main(void) { return 0; }\n")
    if subprocess.run(["cc", "-fsanitize=address,undefined", str(probe), "-o", str(tmp_path / "p")],
                      capture_output=True).returncode != 0:
        pytest.skip("this compiler has no AddressSanitizer/UBSan runtime")
    proc = make(small, "sanitize")
    errs = errors_reported(proc.stdout)  # the scalar path and the -march=native (AVX2) path
    assert len(errs) == 2 and max(errs) <= TOL_V and proc.stdout.count("checks=passed") == 2, proc.stdout


def test_bench_prints_latency_naive_and_footprint(small):
    out = make(small, "bench", "HOT_STEPS=2000", "LOOP_STEPS=100", "TANH_STRIDE=64").stdout
    line = re.search(r"^median_us=(\S+) p99_us=(\S+) max_us=(\S+) naive_median_us=(\S+)$", out, re.M)
    assert line, out
    median, p99, worst, naive = map(float, line.groups())
    assert 0 < median <= p99 <= worst and naive > 0
    assert re.search(r"^loop_median_us=\S+ loop_p99_us=\S+ loop_max_us=\S+", out, re.M)
    assert int(re.search(r"state_bytes=(\d+)", out).group(1)) > 0
    assert int(re.search(r"stack_bytes=(\d+)", out).group(1)) <= 4096
    assert float(re.search(r"fast_tanh_max_err=(\S+)", out).group(1)) < 1e-6
    assert re.search(r"^weights_stream_floor_us=\S+", out, re.M)
    if native_has_avx2():  # the sweep: every 64th float in [0, 10] and its negative (make bench: every 16th)
        sweep = re.search(r"^tanh_max_ulp=(\S+) libm_tanhf_max_ulp=(\S+) .*points=(\d+) stride=64 ", out, re.M)
        assert sweep and float(sweep.group(1)) <= 2.0 and int(sweep.group(3)) > 30_000_000, out
        assert float(re.search(r"^median_us=\S+ .*naive_median_us=(\S+)$", out, re.M).group(1)) > median


def test_odd_widths_pad_panels_and_run_narrow_layers_as_dot_products(work):
    """Widths that are not whole 8-float vectors (20, 12), a hidden layer narrower than 8 (5), inputs that
    are not whole vectors: zero-padded panels, dot-product layers and their tails, on both paths."""
    out = work / "odd"
    manifest = dexport.export_controller(str(actor_file(work, (20, 12, 5), 8, "odd")), out, steps=2000)
    assert manifest["panel_plan"] == "L0: 24; L1: 16; L2: dot; L3: dot"
    make(out, "build/test_O2", "build/test_native")
    for build in ("test_O2", "test_native"):
        run = subprocess.run([str(out / "build" / build)], capture_output=True, text=True, timeout=300)
        errs = errors_reported(run.stdout)
        assert run.returncode == 0 and len(errs) == 1 and errs[0] <= TOL_V, run.stdout + run.stderr


def test_panel_layout_holds_every_weight_once_in_streaming_order():
    rng = np.random.default_rng(0)
    w = rng.standard_normal((200, 200)).astype(np.float32)
    kind, vecs = mlp_c.plan_layer(200)
    assert kind == "panel" and vecs == [9, 8, 8] and mlp_c.plan_layer(4) == ("dot", [])
    flat = mlp_c.panels(w, vecs)
    assert flat.size == w.size
    # panel 1 (outputs 72..135), input row 3 starts at 200 * 72 + 3 * 64
    assert np.array_equal(flat[200 * 72 + 3 * 64: 200 * 72 + 4 * 64], w[72:136, 3])
    kind, vecs = mlp_c.plan_layer(20)
    padded = mlp_c.panels(w[:20, :7], vecs)
    assert vecs == [3] and padded.size == 24 * 7 and np.all(padded.reshape(7, 24)[:, 20:] == 0)


def test_a_vector_tanh_off_by_more_than_two_ulp_fails_the_test_target(small, tmp_path):
    if not native_has_avx2():
        pytest.skip("no AVX2 + FMA on this machine: the vector tanh is not built")
    bad = tmp_path / "badtanh"
    shutil.copytree(small, bad, ignore=shutil.ignore_patterns("build"))
    text = (bad / "avc.c").read_text()
    assert text.count("0x1.11106p-3f") == 1  # the x^5 coefficient (2/15) of the small-argument polynomial
    (bad / "avc.c").write_text(text.replace("0x1.11106p-3f", "0x1.11206p-3f"))
    make(bad, "build/tanh_check")
    run = subprocess.run([str(bad / "build" / "tanh_check"), "256"], capture_output=True, text=True, timeout=300)
    assert run.returncode != 0 and tanh_ulp_reported(run.stdout)[0] > 2.0, run.stdout


def test_kernel_object_needs_no_heap_and_only_libm(small, tmp_path):
    obj = tmp_path / "k.o"
    subprocess.run(["cc", "-std=c99", "-O2", "-c", str(small / "avc.c"), "-o", str(obj)], check=True)
    undefined = set(subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True, check=True).stdout.split()) - {"U"}
    assert undefined <= {"tanhf", "memset", "memcpy"}, undefined
    if native_has_avx2():  # the AVX2 path computes tanh itself: no libm call at all
        subprocess.run(["cc", "-std=c99", "-O3", "-march=native", "-c", str(small / "avc.c"), "-o", str(obj)], check=True)
        undefined = set(subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True, check=True).stdout.split()) - {"U"}
        assert undefined <= {"memset", "memcpy"}, undefined


def test_a_wrong_expected_value_fails_the_test_bench(small, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(small, bad, ignore=shutil.ignore_patterns("build"))
    text = (bad / "avc_vectors.c").read_text()
    head, rows = text.split("const float avc_vec_out", 1)
    first = re.search(r"\{(-?0x[0-9a-f.]+p[-+]\d+f)", rows)  # first expected drive, step 0
    value = float.fromhex(first.group(1)[:-1]) + 3e-5
    rows = rows[:first.start(1)] + float(np.float32(value)).hex() + "f" + rows[first.end(1):]
    (bad / "avc_vectors.c").write_text(head + "const float avc_vec_out" + rows)
    proc = make(bad, "build/test_O2")
    run = subprocess.run([str(bad / "build" / "test_O2")], capture_output=True, text=True)
    assert run.returncode != 0 and "checks=FAILED" in run.stdout, proc.stdout + run.stdout


def test_export_is_deterministic(work, tmp_path):
    path = actor_file(work, (16, 16), 3, "det")
    for k in (1, 2):
        dexport.export_controller(str(path), tmp_path / f"run{k}", steps=2000, prefix="det")
    names = sorted(p.name for p in (tmp_path / "run1").iterdir())
    match, mismatch, errors = filecmp.cmpfiles(tmp_path / "run1", tmp_path / "run2", names, shallow=False)
    assert mismatch == [] and errors == [] and len(match) == len(names) >= 10


def test_bad_inputs_exit_2_and_write_nothing(work, tmp_path, monkeypatch):
    out = tmp_path / "out"
    assert run_cli("export", str(tmp_path / "no_such.pt"), "--out", str(out)) == 2
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(actor_file(work, (16, 16), 4, "c").read_bytes()[:500])
    assert run_cli("export", str(corrupt), "--out", str(out)) == 2
    stochastic = tmp_path / "sac_stochastic.pt"
    torch.save({"format": "avcbench-actor-v1", "agent": "sac", "obs_dim": 200, "act_dim": 4, "hidden": [16],
                "activation": "tanh", "obs_scale": 1.0, "action_scale_v": 2.0,
                "state_dict": ActorMLP(act_dim=8, hidden=(16,)).state_dict(), "provenance": {}}, stochastic)
    assert run_cli("export", str(stochastic), "--out", str(out)) == 2
    monkeypatch.setattr(dexport, "policies_dir", lambda: tmp_path / "empty")
    assert run_cli("export", "td3", "--out", str(out)) == 2
    assert run_cli("export", "--top", "--results", str(tmp_path / "none.json"), "--out", str(out)) == 2
    assert run_cli("export", str(corrupt), "--out", str(out), "--prefix", "Bad-Prefix") == 2
    assert not out.exists()


def test_cli_subprocess_reports_one_line_for_an_unknown_checkpoint(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "bench.cli", "export", "nonsense", "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0 and "nonsense" in proc.stderr


def test_top_controller_is_the_best_worst_case_on_rig_sim1(tmp_path):
    def rec(*reductions):
        return {"psd_peaks": [{"sensor": 1, "freq_hz": 55.0, "reduction_pct": r} for r in reductions]}
    results = {"ddpg": {"rig": {"sim1": rec(90, 10)}, "fir": {"sim1": rec(99)}},
               "td3": {"rig": {"sim1": rec(40, 35)}},
               "bound": {"rig": {"sim1": rec(100, 100)}},  # not exportable
               "sac": {"rig": {"exp2": rec(99, 99)}}}       # another scenario
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"results": results}))
    assert dexport.top_controller(path) == "td3"


# ---------------------------------------------------------------------------------------------------
# linear controllers: random stable systems against scipy references

def f32(a):
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def test_state_space_kernel_equals_dlsim(tmp_path):
    rng = np.random.default_rng(5)
    nx, steps = 10, 10_000
    A = rng.standard_normal((nx, nx))
    A *= 0.97 / np.max(np.abs(np.linalg.eigvals(A)))
    B, C, D = rng.standard_normal((nx, 5)), 0.2 * rng.standard_normal((4, nx)), 0.1 * rng.standard_normal((4, 5))
    v = f32(0.3 * rng.standard_normal((steps, 5)))
    _, u, _ = sig.dlsim((A, B, C, D, 1.0), v)
    assert np.abs(u).max() > 2.0  # the clamp is exercised
    export_state_space(A, B, C, D, tmp_path / "ss", "lqg-test", v, u, prefix="lqg")
    proc = make(tmp_path / "ss", "test")
    assert max(errors_reported(proc.stdout)) <= TOL_V and proc.stdout.count("checks=passed") == 3


def test_fir_bank_feed_forward_equals_lfilter_and_is_fast(tmp_path):
    rng = np.random.default_rng(6)
    steps = 10_000
    W = 0.1 * rng.standard_normal((4, 1, 64))
    x0 = f32(np.sin(2 * np.pi * 55 * np.arange(steps) / 1000) + 0.1 * rng.standard_normal(steps))
    u = np.stack([sig.lfilter(W[o, 0], [1.0], x0) for o in range(4)], axis=1)
    inputs = np.concatenate([f32(0.1 * rng.standard_normal((steps, 4))), x0[:, None]], axis=1)
    export_fir_bank(W, tmp_path / "ff", "fxlms-test", inputs, u, source="reference")
    assert max(errors_reported(make(tmp_path / "ff", "test").stdout)) <= TOL_V
    out = make(tmp_path / "ff", "bench", "HOT_STEPS=5000", "LOOP_STEPS=100").stdout
    assert float(re.search(r"^median_us=(\S+)", out, re.M).group(1)) <= 2.0


def test_fir_bank_imc_equals_a_numpy_reference(tmp_path):
    rng = np.random.default_rng(7)
    steps, taps, gtaps = 10_000, 32, 16
    W = 0.3 * rng.standard_normal((4, 4, taps)) * np.exp(-np.arange(taps) / 8)
    G = 0.2 * rng.standard_normal((4, 4, gtaps)) * np.exp(-np.arange(gtaps) / 4)
    y = f32(0.4 * rng.standard_normal((steps, 4)))
    s_hist, u_hist = np.zeros((taps, 4)), np.zeros((gtaps, 4))  # newest first
    u = np.zeros((steps, 4))
    for n in range(steps):
        s = y[n] - np.einsum("jak,ka->j", G, u_hist)
        s_hist = np.roll(s_hist, 1, axis=0)
        s_hist[0] = s
        u[n] = np.clip(np.einsum("oik,ki->o", W, s_hist), -2.0, 2.0)
        u_hist = np.roll(u_hist, 1, axis=0)
        u_hist[0] = u[n]
    assert np.abs(u).max() == 2.0  # clamped drives feed the model, as in the kernel
    export_fir_bank(W, tmp_path / "imc", "fxlms-fb-test", y, u, source="sensors", secondary=G)
    assert max(errors_reported(make(tmp_path / "imc", "test").stdout)) <= TOL_V


def test_unstable_or_misshaped_linear_controllers_are_refused(tmp_path):
    from plants.errors import BadInput

    v = np.zeros((1000, 4))
    with pytest.raises(BadInput, match="unit circle"):
        export_state_space(1.5 * np.eye(2), np.ones((2, 4)), np.ones((4, 2)), np.zeros((4, 4)), tmp_path / "x", "bad", v, v)
    with pytest.raises(BadInput, match="shape"):
        export_fir_bank(np.ones((3, 1, 8)), tmp_path / "x", "bad", np.zeros((1000, 5)), v)
    assert not (tmp_path / "x").exists()


# ---------------------------------------------------------------------------------------------------
# the linear controllers of the suite, exported end to end

@pytest.fixture(scope="module")
def linear_exports(work):
    """fxlms, fxlms-fb (adapted 2 s on fir/sim1, then frozen; the CLI adapts 10 s) and lqg, each with
    10,000 closed-loop steps of the frozen Python controller as test vectors."""
    out = {}
    for name in dexport.LINEAR_CONTROLLERS:
        out[name] = (work / name, dexport.export_linear(name, work / name, adapt_s=2.0))
    return out


@pytest.mark.parametrize("name", ["fxlms", "fxlms-fb", "lqg"])
def test_linear_controller_kernel_equals_the_frozen_python_controller(linear_exports, name):
    folder, manifest = linear_exports[name]
    assert manifest["vector_steps"] == 10_000 and manifest["replay"] == "closed-loop"
    assert manifest["vector_drive_rms_v"] > 1e-2             # the controller is really driving
    assert manifest["uses_reference"] is (name == "fxlms")   # only the feed-forward one reads x0
    proc = make(folder, "test")
    errs = errors_reported(proc.stdout)
    assert len(errs) == 3 and max(errs) <= TOL_V, proc.stdout
    assert proc.stdout.count("checks=passed") == 3 and "replay=closed-loop" in proc.stdout


def test_linear_kernel_bench_prints_the_contract_line(linear_exports):
    folder, manifest = linear_exports["lqg"]
    assert manifest["kind"] == "state_space" and manifest["drive_history_features"] == 8
    out = make(folder, "bench", "HOT_STEPS=2000", "LOOP_STEPS=100").stdout
    line = re.search(r"^median_us=(\S+) p99_us=(\S+) max_us=(\S+) naive_median_us=(\S+)$", out, re.M)
    assert line, out
    median, p99, worst, naive = map(float, line.groups())
    assert 0 < median <= p99 <= worst and naive > 0


def test_closed_loop_replay_catches_a_wrong_drive(linear_exports, tmp_path):
    """The closed-loop replay still fails a kernel whose drives differ: corrupt one expected drive."""
    folder, _ = linear_exports["fxlms-fb"]
    bad = tmp_path / "bad"
    shutil.copytree(folder, bad, ignore=shutil.ignore_patterns("build"))
    text = (bad / "avc_vectors.c").read_text()
    head, rows = text.split("const float avc_vec_out", 1)
    hit = list(re.finditer(r"\{(-?0x[0-9a-f.]+p[-+]\d+f)", rows))[5000]   # step 5000, actuator 1
    value = float.fromhex(hit.group(1)[:-1]) + 3e-5
    rows = rows[:hit.start(1)] + float(np.float32(value)).hex() + "f" + rows[hit.end(1):]
    (bad / "avc_vectors.c").write_text(head + "const float avc_vec_out" + rows)
    make(bad, "build/test_O2")
    run = subprocess.run([str(bad / "build" / "test_O2")], capture_output=True, text=True)
    assert run.returncode != 0 and "checks=FAILED" in run.stdout, run.stdout


def test_linear_controller_names_pass_the_cli_check_and_unknown_ones_do_not(tmp_path):
    for name in dexport.LINEAR_CONTROLLERS:
        dexport.check_controller(name)          # no "not wired yet"
        assert name in dexport.EXPORTABLE
    assert run_cli("export", "lqr", "--out", str(tmp_path / "o")) == 2   # full-state: not deployable
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------------------
# binary16 weight storage (--weights auto|f16): exact weights, half the bytes

def half_exact_actor_file(folder: Path, hidden, seed: int, name: str) -> Path:
    """A random actor whose every parameter is a binary16 value (so it exports with binary16 weights)."""
    torch.manual_seed(seed)
    actor = ActorMLP(hidden=hidden, obs_scale=20.0)
    with torch.no_grad():
        for prm in actor.parameters():
            prm.copy_(prm.to(torch.float16).to(torch.float32))
    path = folder / f"{name}.pt"
    save_actor(path, actor, "ddpg", {"command": "test", "seed": seed})
    return path


@pytest.fixture(scope="module")
def half_pair(work) -> tuple[Path, Path]:
    """The same binary16-exact actor (200 -> 24 -> 12 -> 4: panel and dot layers, row tails) exported with
    binary16 weights (auto) and with float32 weights (the default)."""
    path = half_exact_actor_file(work, (24, 12), 11, "half")
    f16, f32 = work / "half_f16", work / "half_f32"
    m16 = dexport.export_controller(str(path), f16, steps=2000, weights="auto")
    m32 = dexport.export_controller(str(path), f32, steps=2000)
    assert (m16["weights_dtype"], m32["weights_dtype"]) == ("f16", "f32")
    return f16, f32


def test_binary16_storage_halves_the_weight_bytes_and_says_so(half_pair):
    f16, f32 = half_pair
    m16, m32 = (json.loads((d / "manifest.json").read_text()) for d in half_pair)
    n_w = 200 * 24 + 24 * 12 + 12 * 4
    n_b = 24 + 12 + 4
    assert m16["weights_bytes"] == 2 * n_w + 4 * n_b and m32["weights_bytes"] == 4 * (n_w + n_b)
    assert m16["weights_f32_bytes"] == m32["weights_bytes"] and m16["model_hash"] == m32["model_hash"]
    assert '#define AVC_WEIGHTS_DTYPE "f16"' in (f16 / "avc.h").read_text()
    assert '#define AVC_WEIGHTS_DTYPE "f32"' in (f32 / "avc.h").read_text()
    assert "static const avc_wt avc_w0[" in (f16 / "avc_weights.h").read_text()
    assert "typedef uint16_t avc_wt;" in (f16 / "avc_weights.h").read_text()
    assert not (f32 / "half_check.c").exists()


def test_binary16_kernel_computes_exactly_what_the_float32_kernel_computes(half_pair):
    """Same float32 weights after widening, same sum order: the drives are bit-identical on both paths,
    and within 1e-5 V of PyTorch; the full test target (with half_check) passes."""
    lines = {}
    for folder in half_pair:
        make(folder, "build/test_O2", "build/test_native")
        for build in ("test_O2", "test_native"):
            run = subprocess.run([str(folder / "build" / build)], capture_output=True, text=True, timeout=300)
            assert run.returncode == 0 and max(errors_reported(run.stdout)) <= TOL_V, run.stdout + run.stderr
            lines[(folder.name, build)] = re.search(r"max_abs_err_v=\S+ .*per_actuator_v=\S+", run.stdout).group(0)
    for build in ("test_O2", "test_native"):
        assert lines[("half_f16", build)] == lines[("half_f32", build)], lines
    proc = make(half_pair[0], "test")
    assert proc.stdout.count("checks=passed") == 3 and proc.stdout.count("half_check=passed") == 2, proc.stdout
    if native_has_avx2():  # F16C comes with -march=native on every AVX2 machine we know of
        assert "vector_f16c=checked vector_mismatches=0 simd=avx2" in proc.stdout, proc.stdout


def test_binary16_kernel_passes_the_sanitizers(half_pair, tmp_path):
    probe = tmp_path / "p.c"
    probe.write_text("int main(void) { return 0; }\n")
    if subprocess.run(["cc", "-fsanitize=address,undefined", str(probe), "-o", str(tmp_path / "p")],
                      capture_output=True).returncode != 0:
        pytest.skip("this compiler has no AddressSanitizer/UBSan runtime")
    proc = make(half_pair[0], "sanitize")
    assert max(errors_reported(proc.stdout)) <= TOL_V and proc.stdout.count("checks=passed") == 2, proc.stdout


def test_half_to_float_matches_numpy_on_all_65536_patterns(half_pair):
    make(half_pair[0], "build/half_check_O0")
    dump = subprocess.run([str(half_pair[0] / "build" / "half_check_O0"), "dump"], capture_output=True,
                          text=True, timeout=120, check=True).stdout.split()
    got = np.array([int(x, 16) for x in dump], dtype=np.uint32)
    want = np.arange(65536, dtype=np.uint32).astype(np.uint16).view(np.float16).astype(np.float32)
    assert got.size == 65536
    nan = np.isnan(want)
    assert nan.sum() == 2 * 1023  # 1023 NaN mantissas, both signs
    assert np.array_equal(got[~nan], want[~nan].view(np.uint32))  # +-0, subnormals, normals, +-inf bit-exact
    g = got[nan].view(np.float32)
    assert np.all(np.isnan(g)) and np.array_equal(np.signbit(g), np.signbit(want[nan]))
    assert np.array_equal((got[nan] >> 13) & 1023, np.arange(65536)[nan] & 1023)  # payload kept


@pytest.mark.parametrize("old,new", [("0x1p-24f", "0x1p-23f"),        # subnormals off by 2x
                                     ("(e + 112u) << 23", "(e + 111u) << 23")])  # normals off by 2x
def test_a_wrong_half_conversion_fails_half_check(half_pair, tmp_path, old, new):
    bad = tmp_path / "badhalf"
    shutil.copytree(half_pair[0], bad, ignore=shutil.ignore_patterns("build"))
    text = (bad / "avc.c").read_text()
    assert text.count(old) == 1
    (bad / "avc.c").write_text(text.replace(old, new))
    make(bad, "build/half_check_O0")
    run = subprocess.run([str(bad / "build" / "half_check_O0")], capture_output=True, text=True, timeout=120)
    assert run.returncode != 0 and "half_check=FAILED" in run.stdout, run.stdout


def test_binary16_export_is_deterministic(work, tmp_path):
    path = half_exact_actor_file(work, (16,), 12, "hdet")
    for k in (1, 2):
        dexport.export_controller(str(path), tmp_path / f"run{k}", steps=1000, weights="f16")
    names = sorted(p.name for p in (tmp_path / "run1").iterdir())
    match, mismatch, errors = filecmp.cmpfiles(tmp_path / "run1", tmp_path / "run2", names, shallow=False)
    assert mismatch == [] and errors == [] and "half_check.c" in match


def test_weights_f16_on_an_inexact_actor_is_refused_naming_the_tensor(work, tmp_path):
    from plants.errors import BadInput

    path = actor_file(work, (16, 16), 13, "inexact")
    with pytest.raises(BadInput, match=r"--weights f16: weight net\.0\.weight\[0, \d+\] = .* not exactly representable"):
        dexport.export_controller(str(path), tmp_path / "o", weights="f16")
    with pytest.raises(BadInput, match="--weights 'bf16'"):
        dexport.export_controller(str(path), tmp_path / "o", weights="bf16")
    assert not (tmp_path / "o").exists()
    actor = ActorMLP(hidden=(16,))
    assert mlp_c.resolve_weights_dtype(actor, "auto") == "f32"        # auto falls back to float32
    with torch.no_grad():
        for prm in actor.parameters():
            prm.copy_(prm.to(torch.float16).to(torch.float32))
    assert mlp_c.resolve_weights_dtype(actor, "auto") == "f16" and mlp_c.resolve_weights_dtype(actor, "f32") == "f32"
    with torch.no_grad():
        actor.net[2].weight[3, 5] = 1.0 + 2.0 ** -12                   # one weight between two binary16 values
    assert mlp_c.binary16_inexact(actor).startswith("net.2.weight[3, 5]")


# ---------------------------------------------------------------------------------------------------
# python -m deploy.round_weights

def test_round_weights_makes_an_actor_binary16_exact_and_records_how(work, tmp_path):
    import hashlib

    from agents.mlp import load_actor
    from deploy import round_weights

    src = actor_file(work, (16, 16), 14, "to_round")
    torch.manual_seed(0)
    before, _ = load_actor(src)
    with torch.no_grad():
        before.net[0].bias.copy_(torch.linspace(-0.3, 0.3, 16) + 1e-7)  # biases that binary16 cannot hold
    save_actor(src, before, "ddpg", {"command": "train it", "seed": 14, "wall_time_s": 1.0})
    dst = tmp_path / "rounded.pt"
    assert round_weights.main([str(src), "--dtype", "float16", "--out", str(dst)]) == 0
    after, meta = load_actor(dst)
    assert mlp_c.binary16_inexact(before) is not None and mlp_c.binary16_inexact(after) is None
    rec = meta["provenance"]["rounding"]
    assert rec["source_sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    assert rec["command"].startswith("python -m deploy.round_weights ") and str(dst) in rec["command"]
    assert meta["provenance"]["command"] == "train it" and meta["agent"] == "ddpg"  # the rest is kept
    pairs = [(a.double(), b.double()) for (k, a), b in zip(after.state_dict().items(), before.state_dict().values())
             if k.endswith("weight")]
    rel = max(float(((a - b).abs() / b.abs()).max()) for a, b in pairs)
    assert rec["max_rel_change"] == pytest.approx(rel, rel=1e-6)
    for a, b in pairs:  # nearest binary16: half an ulp, relative in the normal range, absolute below it
        normal = b.abs() >= 2.0 ** -14
        assert float(((a - b).abs() / b.abs())[normal].max()) <= 2.0 ** -11
        assert float(torch.cat([(a - b).abs()[~normal], torch.zeros(1, dtype=a.dtype)]).max()) <= 2.0 ** -25
    assert sum(t["subnormal"] for t in rec["tensors"].values()) > 0  # this random actor has tiny weights
    assert torch.equal(after.net[0].bias, before.net[0].bias)  # biases stay float32, unchanged
    # in place, twice: the second pass changes nothing and keeps the first record
    assert round_weights.main([str(dst), "--out", str(dst)]) == 0
    again = load_actor(dst)[1]["provenance"]["rounding"]
    assert again["max_rel_change"] == 0.0 and again["previous"]["source_sha256"] == rec["source_sha256"]


def test_round_weights_refuses_overflow_and_bad_files_writing_nothing(work, tmp_path, capsys):
    from deploy import round_weights

    big = ActorMLP(hidden=(16,))
    with torch.no_grad():
        big.net[2].weight[1, 2] = 70000.0  # beyond binary16's 65504
    src = tmp_path / "big.pt"
    save_actor(src, big, "ddpg", {"command": "test", "seed": 0})
    out = tmp_path / "out.pt"
    assert round_weights.main([str(src), "--out", str(out)]) == 2
    assert "net.2.weight" in capsys.readouterr().err and not out.exists()
    assert round_weights.main([str(tmp_path / "missing.pt"), "--out", str(out)]) == 2
    assert round_weights.main([str(src), "--dtype", "int8", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--dtype 'int8'" in err and not out.exists()


def test_the_command_refuses_binary16_storage_of_an_inexact_actor_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "f16"
    assert run_cli("export", "ddpg", "--out", str(out), "--weights", "f16", "--steps", "1000") == 2
    err = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert len(err) == 1 and "not exactly representable in binary16" in err[0]
    assert not out.exists()
