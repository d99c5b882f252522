"""The FIR plant's stepping is the paper's convolution sum, whatever the batch layout, dtype or
history wrap-around; simulate() is the same system; resets and the rig's row blocks keep numerics."""
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from plants.fir import RING_TAPS, FIRPlant, load_fir_plant

REPO = Path(__file__).resolve().parents[1]


def convolve_reference(weights, drive):
    """y[b, n, o] = sum_i (w[b, o, i] * x[b, :, i])[n] by np.convolve, path by path. weights (4,5,N) or (B,4,5,N)."""
    b, t, _ = drive.shape
    w = np.broadcast_to(weights, (b,) + weights.shape[-3:])
    y = np.zeros((b, t, 4))
    for r in range(b):
        for o in range(4):
            for i in range(5):
                y[r, :, o] += np.convolve(drive[r, :, i], w[r, o, i])[:t]
    return y


def step_all(plant, drive):
    return np.stack([plant.step(drive[:, n]) for n in range(drive.shape[1])], axis=1)


@pytest.fixture(scope="module")
def shipped():
    return load_fir_plant().weights


# long enough to wrap the ring buffer several times (it holds RING_TAPS * N samples)
T = 3 * RING_TAPS * 50 + 17


@pytest.mark.parametrize("batch", [1, 3, 2100])  # 2100 rows: the compiled kernel, 132 column blocks (the last one partial)
def test_stepping_equals_np_convolve_per_path_shared_weights(shipped, batch):
    drive = np.random.default_rng(batch).uniform(-1, 1, (batch, T, 5))
    y = step_all(FIRPlant(shipped, batch_size=batch), drive)
    ref = convolve_reference(shipped, drive[:min(batch, 5)])
    np.testing.assert_allclose(y[:len(ref)], ref, rtol=0, atol=1e-12)
    if batch > 5:  # every row is its own plant copy: the last row too
        np.testing.assert_allclose(y[-1:], convolve_reference(shipped, drive[-1:]), rtol=0, atol=1e-12)


@pytest.mark.parametrize("batch", [1, 4, 37, 2100])  # 2100: the compiled kernel
def test_stepping_equals_np_convolve_per_path_per_row_weights(shipped, batch):
    rng = np.random.default_rng(10 + batch)
    w = shipped[None] * rng.uniform(0.5, 1.5, (batch, 4, 5, 1)) + 0.01 * rng.standard_normal((batch, 4, 5, 50))
    drive = rng.uniform(-1, 1, (batch, T, 5))
    y = step_all(FIRPlant(w), drive)
    np.testing.assert_allclose(y, convolve_reference(w, drive), rtol=0, atol=1e-12)
    assert not np.allclose(y[0], step_all(FIRPlant(w[:1] * 0 + shipped), drive[:1])[0]), "rows use their own weights"


@pytest.mark.parametrize("per_row", [False, True])
def test_compiled_kernel_is_bit_identical_for_any_thread_count_and_row_position(shipped, per_row):
    """Row r of a batch of 600 (compiled kernel) gives exactly what it gives in a batch of 16 rows, on 1
    or 2 threads, and the single-plant result to float32 rounding."""
    import numba

    from plants import fir_kernel
    rng = np.random.default_rng(7)
    w = shipped[None] * rng.uniform(0.5, 1.5, (600, 4, 5, 1)) if per_row else shipped
    drive = rng.uniform(-1, 1, (600, 400, 5)).astype(np.float32)

    def run(rows, threads):
        plant = FIRPlant(w[rows] if per_row else shipped, batch_size=None if per_row else len(rows),
                         dtype=np.float32, kernel="compiled")
        assert isinstance(plant._hist, fir_kernel.BlockedHistory)
        plant._hist.threads = threads
        plant._hist.adaptive = False  # the C kernel: use exactly these threads
        return step_all(plant, drive[rows])

    every = np.arange(600)
    one, two = run(every, 1), run(every, min(2, numba.config.NUMBA_NUM_THREADS))
    np.testing.assert_array_equal(one, two)
    some = np.array([599, 17, 0] + list(range(100, 113)))  # another batch, other positions
    np.testing.assert_array_equal(run(some, 1), one[some])
    for r in (0, 17, 599):
        single = step_all(FIRPlant(w[r] if per_row else shipped, dtype=np.float32), drive[r:r + 1])[0]
        np.testing.assert_allclose(single, one[r], rtol=0, atol=1e-6)


def test_float32_stepping_matches_float64_to_single_precision(shipped):
    drive = np.random.default_rng(2).uniform(-1, 1, (8, 400, 5))
    y64 = step_all(FIRPlant(shipped, batch_size=8), drive)
    y32 = step_all(FIRPlant(shipped, batch_size=8, dtype=np.float32), drive.astype(np.float32))
    assert y32.dtype == np.float32
    np.testing.assert_allclose(y32, y64, rtol=0, atol=1e-5 * np.abs(y64).max())


def test_simulate_equals_stepping_and_continues_the_same_state(shipped):
    drive = np.random.default_rng(3).uniform(-1, 1, (2, T, 5))
    stepped = step_all(FIRPlant(shipped, batch_size=2), drive)
    plant = FIRPlant(shipped, batch_size=2)
    first = plant.simulate(drive[:, :333])
    rest = step_all(plant, drive[:, 333:])  # stepping carries on from simulate's state
    np.testing.assert_allclose(np.concatenate([first, rest], axis=1), stepped, rtol=0, atol=1e-12)


def test_window_is_the_newest_first_drive_history(shipped):
    plant = FIRPlant(shipped, batch_size=2)
    drive = np.random.default_rng(4).uniform(-1, 1, (2, T, 5))
    step_all(plant, drive)
    want = drive[:, ::-1][:, :50].reshape(2, 250)
    np.testing.assert_array_equal(plant.window(), want)


def test_masked_reset_clears_only_those_rows(shipped):
    drive = np.random.default_rng(5).uniform(-1, 1, (3, 120, 5))
    plant = FIRPlant(shipped, batch_size=3)
    step_all(plant, drive)
    plant.reset(np.array([False, True, False]))
    nxt = plant.step(np.zeros((3, 5)))
    np.testing.assert_array_equal(nxt[1], 0)
    assert np.abs(nxt[[0, 2]]).min() > 0
    np.testing.assert_allclose(plant.window()[0, 5:], drive[0, ::-1][:49].reshape(-1))


def test_frequency_response_is_the_dtft_of_the_taps(shipped):
    f = np.array([52.0, 55.0, 58.0])
    h = FIRPlant(shipped).frequency_response(f)
    k = np.arange(50)
    want = np.einsum("oik,fk->oif", shipped, np.exp(-2j * np.pi * np.outer(f, k) / 1000.0))
    np.testing.assert_allclose(h, want, atol=1e-12)


def test_wrong_drive_shape_is_refused(shipped):
    with pytest.raises(ValueError):
        FIRPlant(shipped, batch_size=2).step(np.zeros((3, 5)))


def test_rig_row_blocks_do_not_change_its_numerics():
    """The rig steps large batches in row blocks; every row must equal the same rig stepped alone."""
    from plants.rig import RigPlant

    big = RigPlant(batch_size=1100, seed=0)
    assert big._chunk_rows < 1100, "the batch is split in row blocks"
    drive = np.random.default_rng(6).uniform(-2, 2, (80, 1100, 5))
    ys = np.stack([big.step(d) for d in drive], axis=1)
    whole = RigPlant(batch_size=1100, seed=0)  # same noise stream, one product over all rows
    whole._chunk_rows = 10**9
    want = np.stack([whole.step(d) for d in drive], axis=1)
    np.testing.assert_array_equal(ys, want)


def test_blas_and_compiled_histories_agree_and_an_unknown_kernel_is_refused(shipped):
    drive = np.random.default_rng(8).uniform(-1, 1, (40, 300, 5))
    blas = step_all(FIRPlant(shipped, batch_size=40, kernel="blas"), drive)
    compiled = step_all(FIRPlant(shipped, batch_size=40, kernel="compiled"), drive)
    np.testing.assert_allclose(compiled, blas, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="kernel"):
        FIRPlant(shipped, batch_size=4, kernel="gpu")


# -- the C kernel (float32) -------------------------------------------------------------------------
def c_or_skip():
    from plants import _fir_c

    if _fir_c.load() is None:
        pytest.skip(f"no C kernel here: {_fir_c.status()['c_kernel_unavailable']}")


def run_kernel(w, drive, kernel, threads=None):
    """Step a float32 plant (shared (4,5,N) or per-row (B,4,5,N) weights) through ``drive`` (B, T, 5)."""
    shared = w.ndim == 3
    plant = FIRPlant(w, batch_size=drive.shape[0] if shared else None, dtype=np.float32, kernel=kernel)
    hist = plant._hist
    if threads is not None:
        hist.threads = threads
        if hist.kernel == "c":
            hist.adaptive = False
    return step_all(plant, drive), hist


@pytest.mark.parametrize("per_row", [False, True])
@pytest.mark.parametrize("batch", [2, 5, 16, 33, 700])  # 700 rows: 44 blocks, the last one partial
def test_c_kernel_is_bit_identical_to_the_numba_kernel_on_one_and_two_threads(shipped, per_row, batch):
    c_or_skip()
    rng = np.random.default_rng(100 + batch)
    w = shipped[None] * rng.uniform(0.5, 1.5, (batch, 4, 5, 1)) if per_row else shipped
    drive = rng.uniform(-1, 1, (batch, T, 5)).astype(np.float32)  # T wraps the history twice
    want, nb = run_kernel(w, drive, "numba", threads=1)
    assert nb.kernel == "numba"
    for threads in (1, 2):
        got, hist = run_kernel(w, drive, "compiled", threads=threads)
        assert hist.kernel == "c"
        np.testing.assert_array_equal(got, want)
        if threads == 2 and batch == 700 and (os.cpu_count() or 1) > 1:
            assert hist.worker_chunks > 0, "the pool's worker took part"


def test_c_kernel_is_bit_identical_to_numba_on_random_weights_and_history(shipped):
    """Random taps of both signs, large drives, rows reset and overwritten mid-run: still exactly numba."""
    c_or_skip()
    rng = np.random.default_rng(11)
    w = rng.standard_normal((300, 4, 5, 50))
    drive = rng.uniform(-3, 3, (300, 400, 5)).astype(np.float32)
    out = {}
    for kernel in ("numba", "compiled"):
        plant = FIRPlant(w.copy(), dtype=np.float32, kernel=kernel)  # a copy: set_rows writes the plant's weights
        plant._hist.threads = 2
        ys = [plant.step(drive[:, n]) for n in range(200)]
        plant.reset(np.arange(300) % 7 == 3)
        plant.set_rows([5, 250], window=rng.uniform(-1, 1, (2, 250)) if kernel == "numba" else out["win"])
        out.setdefault("win", plant.window()[[5, 250]])
        plant.set_rows([9], weights=2 * w[9:10])
        ys += [plant.step(drive[:, n]) for n in range(200, 400)]
        out[kernel] = np.stack(ys, axis=1)
    np.testing.assert_array_equal(out["compiled"], out["numba"])


def test_float32_batches_use_the_c_kernel_from_two_rows_and_float64_keeps_blas_and_numba(shipped):
    from plants import fir_kernel

    c_or_skip()
    assert isinstance(FIRPlant(shipped, batch_size=2, dtype=np.float32)._hist, fir_kernel.BlockedHistory)
    assert FIRPlant(shipped, batch_size=2, dtype=np.float32)._hist.kernel == "c"
    assert isinstance(FIRPlant(shipped, batch_size=2)._hist, fir_kernel.GemmHistory)  # float64
    assert FIRPlant(shipped, batch_size=2, dtype=np.float32, kernel="numba")._hist.kernel == "numba"


def test_c_kernel_can_be_switched_off_and_then_numba_steps_the_batch(tmp_path):
    """AVCBENCH_FIR_KERNEL=numba: a small float32 batch goes back to BLAS, a compiled one steps on numba,
    with the same numbers as the C kernel."""
    script = (
        "import numpy as np\n"
        "from plants.fir import FIRPlant, load_fir_plant\n"
        "from plants import _fir_c\n"
        "w = load_fir_plant().weights\n"
        "p = FIRPlant(w, batch_size=40, dtype=np.float32, kernel='compiled')\n"
        "d = np.random.default_rng(0).uniform(-1, 1, (30, 40, 5)).astype(np.float32)\n"
        "y = np.stack([p.step(x) for x in d])\n"
        "np.save(%r, y)\n"
        "auto = FIRPlant(w, batch_size=40, dtype=np.float32)._hist.kernel\n"
        "print(p._hist.kernel, auto, _fir_c.status()['c_kernel_unavailable'])\n")
    outs = {}
    for mode in ("numba", "auto"):
        env = dict(os.environ, AVCBENCH_FIR_KERNEL=mode)
        path = tmp_path / f"{mode}.npy"
        proc = subprocess.run([sys.executable, "-c", script % str(path)], cwd=REPO, env=env, capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        outs[mode] = (proc.stdout.split(), np.load(path))
    assert outs["numba"][0] == ["numba", "blas", "AVCBENCH_FIR_KERNEL=numba"]
    if outs["auto"][0][0] == "c":
        assert outs["auto"][0][1] == "c"
        np.testing.assert_array_equal(outs["auto"][1], outs["numba"][1])


def test_c_kernel_builds_into_an_empty_cache_from_two_processes_at_once(tmp_path):
    """Two processes compile into the same empty cache together: both load a whole library, and one
    file is left (written under a temporary name, then renamed)."""
    c_or_skip()
    env = dict(os.environ, AVCBENCH_CACHE_DIR=str(tmp_path / "cache"))
    code = "from plants import _fir_c; print(_fir_c.status()['c_kernel'])"
    procs = [subprocess.Popen([sys.executable, "-c", code], cwd=REPO, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=180) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], results
    assert all(out.strip() in ("extension", "ctypes") for out, _ in results), results
    files = sorted(f.name for f in (tmp_path / "cache").iterdir())
    assert len(files) == 1 and not files[0].startswith("."), files


def test_c_kernel_pool_survives_fork(shipped):
    """A child forked after the pool ran makes its own pool and steps to the same numbers (no hang)."""
    c_or_skip()
    drive = np.random.default_rng(12).uniform(-1, 1, (512, 60, 5)).astype(np.float32)
    want, hist = run_kernel(shipped, drive, "compiled", threads=2)  # the parent's pool is running
    r, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            # the caller takes back chunks a descheduled worker has not started, so on a loaded machine
            # one run may not show the child's own worker at work: try a few times
            equal, worked = True, (os.cpu_count() or 1) < 2
            for _ in range(5):
                got, h = run_kernel(shipped, drive, "compiled", threads=2)
                equal &= bool(np.array_equal(got, want))
                worked |= h.worker_chunks > 0
                if worked:
                    break
            os.write(wfd, b"ok" if equal and worked else (b"mismatch" if not equal else b"no-worker"))
        finally:
            os._exit(0)
    os.close(wfd)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        done, _ = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        time.sleep(0.05)
    else:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
        pytest.fail("the forked child hung in the kernel")
    assert os.read(r, 16) == b"ok"
    os.close(r)


def test_c_kernel_thread_count_from_the_environment_is_checked(monkeypatch):
    from plants import fir_kernel
    from plants.errors import BadInput

    monkeypatch.setenv("AVCBENCH_FIR_THREADS", "3")
    assert fir_kernel.c_threads() == 3
    for bad in ("two", "0"):
        monkeypatch.setenv("AVCBENCH_FIR_THREADS", bad)
        with pytest.raises(BadInput, match="AVCBENCH_FIR_THREADS"):
            fir_kernel.c_threads()


def test_c_kernel_refuses_a_drive_of_the_wrong_size_or_type(shipped):
    c_or_skip()
    hist = FIRPlant(shipped, batch_size=20, dtype=np.float32)._hist
    for bad in (np.zeros((19, 5), np.float32), np.zeros((20, 5), np.float64), np.zeros((20, 10), np.float32)[:, ::2]):
        with pytest.raises(ValueError, match="drive"):
            hist._c.step(*hist._ptr[:1], hist.nblk, hist.buf.shape[1], 100, hist._ptr[1], hist.k, 0,
                         bad, 20, np.empty((20, 4), np.float32), 1, 2, 0, 0, 0)


def test_c_kernel_plain_library_build_for_ctypes_gives_the_same_numbers(shipped, tmp_path, monkeypatch):
    """Without Python headers the kernel is built as a plain library and called through ctypes: same
    numbers as the extension, same refusal of a bad drive."""
    from plants import _fir_c

    c_or_skip()
    monkeypatch.setenv("AVCBENCH_CACHE_DIR", str(tmp_path))
    lib = _fir_c._CtypesKernel(_fir_c._build(_fir_c._compiler(), _fir_c.CFLAGS, "lib"))
    assert lib.cpu_ok()
    drive = np.random.default_rng(13).uniform(-1, 1, (40, 300, 5)).astype(np.float32)
    want, _ = run_kernel(shipped, drive, "compiled", threads=1)
    plant = FIRPlant(shipped, batch_size=40, dtype=np.float32, kernel="compiled")
    plant._hist._c = lib
    np.testing.assert_array_equal(step_all(plant, drive), want)
    hist = plant._hist
    with pytest.raises(ValueError, match="drive"):
        lib.step(hist._ptr[0], hist.nblk, hist.buf.shape[1], 100, hist._ptr[1], hist.k, 0,
                 np.zeros((39, 5), np.float32), 40, np.empty((40, 4), np.float32), 1, 2, 0, 0, 0)


def test_c_kernel_pool_shared_by_plants_of_different_sizes_stepped_in_turn(shipped):
    """One pool serves every plant: jobs of 700 and 300 rows (different chunk counts) alternate on
    2 threads, and each plant still steps to exactly its numba numbers."""
    c_or_skip()
    rng = np.random.default_rng(14)
    drives = {b: rng.uniform(-1, 1, (b, 300, 5)).astype(np.float32) for b in (700, 300)}
    want = {b: run_kernel(shipped, d, "numba", threads=1)[0] for b, d in drives.items()}
    plants = {}
    for b in drives:
        plants[b] = FIRPlant(shipped, batch_size=b, dtype=np.float32, kernel="compiled")
        plants[b]._hist.threads, plants[b]._hist.adaptive = 2, False
    got = {b: [] for b in drives}
    for n in range(300):
        for b, plant in plants.items():
            got[b].append(plant.step(drives[b][:, n]))
    for b in drives:
        np.testing.assert_array_equal(np.stack(got[b], axis=1), want[b])


def test_c_kernel_caller_takes_back_chunks_of_a_stalled_worker_and_stays_exact(shipped):
    """A worker that stalls after claiming a chunk (made to sleep 3 ms, as if pre-empted) does not hold
    the step up: the caller takes the chunk back and computes it; the late worker's result is dropped,
    the numbers stay exact, and a plant freed while a worker is late is safe (quiesce)."""
    from plants import _fir_c

    c_or_skip()
    kern = _fir_c.load()
    drive = np.random.default_rng(15).uniform(-1, 1, (1024, 40, 5)).astype(np.float32)
    want, _ = run_kernel(shipped, drive, "numba", threads=1)
    # On a loaded machine the worker may not be scheduled in time to claim a chunk at all (then there
    # is nothing to take back), or the caller itself is pre-empted: up to 5 tries, each exact, and
    # one of them must show the take-back and a wall time below one stall per step.
    tries = []
    for _ in range(5):
        before = kern.stolen()
        kern.set_spin(-1, 3_000_000)
        try:
            t0 = time.perf_counter()
            got, hist = run_kernel(shipped, drive, "compiled", threads=2)
            wall = time.perf_counter() - t0
            del hist
            run_kernel(shipped, drive[:, :2], "compiled", threads=2)  # freed while a worker is late
        finally:
            kern.set_spin(-1, 0)
        np.testing.assert_array_equal(got, want)
        tries.append((kern.stolen() - before, wall))
        if (tries[-1][0] > 0 or (os.cpu_count() or 1) == 1) and wall < 40 * 3e-3:
            break
    else:
        pytest.fail(f"no try both took chunks back and beat one 3 ms stall per step: (chunks taken back, "
                    f"wall s) per try {tries}")
