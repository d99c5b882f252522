"""The measurement loader reads every accepted file form back exactly, and refuses every bad file with
a one-line BadInput that names the file and the column / row at fault (never another exception)."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.io
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plants.errors import BadInput
from plants.measurements import Measurement, load_measurement, save_measurement

SEPARATORS = [",", ";", "\t", " ", "   "]
FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _write_csv(path, names, data, sep, quote, comments=(), trailing_empty=False):
    q = (lambda s: f'"{s}"') if quote else (lambda s: s)
    lines = [f"# {c}" if i % 2 == 0 else f"% {c}" for i, c in enumerate(comments)]
    tail = sep if (trailing_empty and sep.strip()) else ""
    lines.append(sep.join(q(n) for n in names) + tail)
    for row in data:
        lines.append(sep.join(repr(float(v)) for v in row) + tail)
    path.write_text("\n".join(lines) + "\n")


# --------------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------------

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@FAST
@given(sep=st.sampled_from(SEPARATORS), quote=st.booleans(), trailing=st.booleans(),
       n_in=st.integers(1, 3), n_out=st.integers(1, 3), n=st.integers(2, 30),
       fs_hz=st.sampled_from([100.0, 1000.0, 51200.0]), comment=st.booleans(), data=st.data())
def test_csv_round_trip_every_separator_and_quoting(tmp_path, sep, quote, trailing, n_in, n_out, n, fs_hz,
                                                    comment, data):
    values = np.array(data.draw(st.lists(st.lists(finite, min_size=n_in + n_out, max_size=n_in + n_out),
                                         min_size=n, max_size=n)))
    t = np.arange(n) / fs_hz
    names = ["t"] + [f"x{i}" for i in range(n_in)] + [f"d{i + 1}" for i in range(n_out)]
    path = tmp_path / "rec.csv"
    _write_csv(path, names, np.column_stack([t, values]), sep, quote,
               comments=["made by hand", "second note"] if comment else (), trailing_empty=trailing)
    m = load_measurement(path)
    assert m.input_names == names[1:1 + n_in] and m.output_names == names[1 + n_in:]
    np.testing.assert_array_equal(m.inputs, values[:, :n_in])
    np.testing.assert_array_equal(m.outputs, values[:, n_in:])
    assert m.fs_hz == pytest.approx(fs_hz, rel=1e-9)
    assert m.inputs.dtype == np.float64 and m.inputs.shape == (n, n_in)


@pytest.mark.parametrize("suffix", [".csv", ".npz", ".mat"])
def test_save_then_load_returns_the_same_record(tmp_path, suffix):
    rng = np.random.default_rng(0)
    x = {f"x{i}": rng.standard_normal(500) for i in range(5)}
    d = {f"d{i}": rng.standard_normal(500) for i in range(1, 5)}
    path = tmp_path / f"rec{suffix}"
    save_measurement(path, x, d, fs_hz=1000.0, header="avcbench test --seed 0")
    m = load_measurement(path)
    assert m.input_names == list(x) and m.output_names == list(d) and m.fs_hz == pytest.approx(1000.0)
    tol = 1e-6 if suffix == ".npz" else 1e-8  # npz stores float32
    np.testing.assert_allclose(m.inputs, np.column_stack(list(x.values())), rtol=tol, atol=tol)
    np.testing.assert_allclose(m.outputs, np.column_stack(list(d.values())), rtol=tol, atol=tol)
    if suffix == ".npz":
        with np.load(path) as z:
            assert str(z["note"]) == "avcbench test --seed 0" and z["x0"].dtype == np.float32
    if suffix == ".csv":
        assert path.read_text().startswith("# avcbench test --seed 0\nt,")
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left behind


def test_fs_comes_from_t_then_option_then_file_variable(tmp_path):
    path = tmp_path / "rec.npz"
    np.savez(path, x0=np.zeros(10), d1=np.ones(10), fs=np.float64(250.0))
    assert load_measurement(path).fs_hz == 250.0
    assert load_measurement(path, fs_hz=500.0).fs_hz == 500.0
    path2 = tmp_path / "rec2.npz"
    np.savez(path2, t=np.arange(10) / 2000.0, x0=np.zeros(10), d1=np.ones(10), fs=np.float64(250.0))
    assert load_measurement(path2).fs_hz == pytest.approx(2000.0)
    with pytest.raises(BadInput, match="--fs 100 Hz disagrees with the time column 't'"):
        load_measurement(path2, fs_hz=100.0)


def test_named_columns_and_mat_variables(tmp_path):
    path = tmp_path / "wh.mat"
    scipy.io.savemat(path, {"uBench": np.arange(8.0).reshape(-1, 1), "yBench": np.arange(8.0)[None, :] * 2,
                            "fs": 51200.0})
    m = load_measurement(path, inputs=["uBench"], outputs="yBench")
    assert m.fs_hz == 51200.0 and m.inputs.shape == (8, 1)
    np.testing.assert_array_equal(m.outputs[:, 0], 2 * np.arange(8.0))


def test_default_columns_are_in_numeric_order(tmp_path):
    path = tmp_path / "rec.csv"
    path.write_text("d10 d2 x1 x0 other\n" + "1 2 3 4 5\n" * 3)
    m = load_measurement(path, fs_hz=10)
    assert m.input_names == ["x0", "x1"] and m.output_names == ["d2", "d10"]


def test_decimal_comma_with_semicolons(tmp_path):
    path = tmp_path / "rec.csv"
    path.write_text("x0;d1\n1,5;2,25\n3,0;4,5\n")
    m = load_measurement(path, fs_hz=1)
    np.testing.assert_array_equal(m.inputs[:, 0], [1.5, 3.0])


# --------------------------------------------------------------------------------------------
# refusals: each names the file and the column/row
# --------------------------------------------------------------------------------------------

GOOD = "# note\nt,x0,d1\n0,1,2\n0.001,3,4\n0.002,5,6\n0.003,7,8\n"


@pytest.mark.parametrize("text, kwargs, expected", [
    (GOOD, {"inputs": ["x9"]}, r"no column 'x9' for --inputs \(columns: t, x0, d1\)"),
    (GOOD, {"outputs": ["d1", "dd"]}, r"no column 'dd' for --outputs"),
    (GOOD.replace("5,6", "nan,6"), {}, r"column 'x0', line 5 \(data row 3\).*not finite"),
    (GOOD.replace("5,6", "5,inf"), {}, r"column 'd1', line 5 \(data row 3\).*not finite"),
    (GOOD.replace("3,4", "3,abc"), {}, r"line 4 \(data row 2\), column 'd1': 'abc' is not a number"),
    (GOOD.replace("3,4", "3,"), {}, r"line 4 \(data row 2\), column 'd1': empty cell"),
    (GOOD.replace("3,4", "3"), {}, r"line 4 \(data row 2\): 2 cells but the header has 3 columns"),
    (GOOD, {"min_samples": 50}, r"the record has 4 samples; at least 50 are needed"),
    (GOOD.replace("0.002,", "0.001,"), {}, r"column 't', line 5 \(data row 3\).*does not increase"),
    (GOOD.replace("0.002,", "0.0025,"), {}, r"column 't', line 5 \(data row 3\).*non-uniform"),
    ("x0,d1\n1,2\n3,4\n", {}, r"no sampling rate.*give --fs"),
    ("a,d1\n1,2\n3,4\n", {"fs_hz": 1}, r"no input columns.*--inputs \(columns: a, d1\)"),
    ("x0,b\n1,2\n3,4\n", {"fs_hz": 1}, r"no output columns.*--outputs"),
    ("1,2\n3,4\n", {"fs_hz": 1}, r"the first row is not a header"),
    ("# only a comment\n", {}, r"no header row"),
    ("x0,x0,d1\n1,2,3\n", {"fs_hz": 1}, r"column 'x0' appears twice"),
    (GOOD, {"fs_hz": -5.0}, r"--fs"),
])
def test_bad_csv_is_refused_with_file_and_place_named(tmp_path, text, kwargs, expected):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(BadInput, match=expected) as info:
        load_measurement(path, **kwargs)
    message = str(info.value)
    assert str(path) in message and "\n" not in message


def test_bad_npz_files_are_refused(tmp_path):
    unequal = tmp_path / "unequal.npz"
    np.savez(unequal, x0=np.zeros(10), d1=np.zeros(9), fs=1.0)
    with pytest.raises(BadInput, match=r"unequal lengths \(x0=10, d1=9\)"):
        load_measurement(unequal)
    nan = tmp_path / "nan.npz"
    d1 = np.zeros(10)
    d1[7] = np.nan
    np.savez(nan, x0=np.zeros(10), d1=d1, fs=1.0)
    with pytest.raises(BadInput, match=r"column 'd1', row 7"):
        load_measurement(nan)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(BadInput, match="not a readable .npz"):
        load_measurement(garbage)
    with pytest.raises(BadInput, match="no such file"):
        load_measurement(tmp_path / "missing.csv")


CORRUPTIONS = ["text", "nan", "drop_cell", "extra_cell", "time_back", "drop_header", "truncate", "bytes",
               "blank_name"]


@FAST
@given(kind=st.sampled_from(CORRUPTIONS), sep=st.sampled_from(SEPARATORS), row=st.integers(0, 9),
       col=st.integers(0, 2), junk=st.text(alphabet="abc!?@ \t", min_size=1, max_size=5),
       cut=st.integers(0, 200), blob=st.binary(max_size=64))
def test_random_corruptions_are_refused_with_bad_input_only(tmp_path, kind, sep, row, col, junk, cut, blob):
    names = ["t", "x0", "d1"]
    data = np.column_stack([np.arange(10) / 100.0, np.arange(10.0), -np.arange(10.0)])
    cells = [[repr(float(v)) for v in r] for r in data]
    header = list(names)
    if kind == "text":
        cells[row][col] = "x" + junk.strip().replace(sep.strip() or " ", "") + "y"
    elif kind == "nan":
        cells[row][col] = "nan"
    elif kind == "drop_cell":
        del cells[row][col]
    elif kind == "extra_cell":
        cells[row].append("1.0")
    elif kind == "time_back":
        cells[row][0] = repr(-1.0 - row)
    elif kind == "blank_name":
        header[col] = '""'
    text = "\n".join([sep.join(header)] + [sep.join(r) for r in cells]) + "\n"
    if kind == "drop_header":
        text = text.split("\n", 1)[1]
    path = tmp_path / "c.csv"
    if kind == "truncate":
        path.write_text(text[:cut])
    elif kind == "bytes":
        path.write_bytes(blob)
    else:
        path.write_text(text)
    try:
        m = load_measurement(path, min_samples=10)
    except BadInput as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)
    else:
        # only a corruption that left a valid record may pass, and then it must read back consistently
        assert kind == "truncate" and isinstance(m, Measurement)
        assert m.inputs.shape[0] >= 10 and np.isfinite(m.inputs).all()
