"""The FIR plant's stepping is the paper's convolution sum, whatever the batch layout, dtype or
history wrap-around; simulate() is the same system; resets and the rig's row blocks keep numerics."""
import numpy as np
import pytest

from plants.fir import RING_TAPS, FIRPlant, load_fir_plant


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
