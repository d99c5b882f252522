"""Measurement files: load and save multi-channel records (the contract's "Measurement files (DATA)").

A measurement is a set of equally long, uniformly sampled columns: inputs (drives, volts) and
outputs (sensors, volts). Accepted files:

- CSV (any suffix other than ``.npz``/``.mat``): a header row of column names (quoted or not), then one
  row per sample; separated by comma, semicolon, tab or whitespace (detected from the header); empty
  trailing columns, blank lines and comment lines starting with ``#`` or ``%`` are ignored.
- ``.npz`` (numpy) or ``.mat`` (MATLAB, read with ``scipy.io.loadmat``): each 1-D (or N x 1 / 1 x N)
  numeric variable is a column; scalar variables are not columns (a scalar ``fs`` gives the rate).

Sampling rate: a column ``t`` (seconds, uniform and increasing) gives it, else the ``fs_hz`` argument
(``--fs``), else a scalar variable ``fs`` in the file. Default inputs are the columns named
``x<digits>`` and default outputs the columns named ``d<digits>``, in numeric order.

Every refusal is a :class:`plants.errors.BadInput` whose one-line message names the file and the
column and/or row at fault.
"""
from __future__ import annotations

import csv
import io
import math
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plants.errors import BadInput
from plants.fileio import atomic_path, atomic_write_text

__all__ = ["Measurement", "load_measurement", "save_measurement"]

_INPUT_RE = re.compile(r"^x(\d+)$")
_OUTPUT_RE = re.compile(r"^d(\d+)$")
_RESERVED = {"t", "fs", "note"}


@dataclass
class Measurement:
    """A uniformly sampled record.

    inputs: (T, n_in) float64, volts; outputs: (T, n_out) float64, volts; fs_hz: samples per second.
    """

    path: str
    inputs: np.ndarray
    outputs: np.ndarray
    input_names: list[str]
    output_names: list[str]
    fs_hz: float

    @property
    def samples(self) -> int:
        """Number of samples T."""
        return int(self.inputs.shape[0])

    @property
    def seconds(self) -> float:
        """Duration T / fs_hz in seconds."""
        return self.samples / self.fs_hz


# ----------------------------------------------------------------------------------------------
# reading the raw columns
# ----------------------------------------------------------------------------------------------

class _Columns:
    """Raw columns read from a file: name -> 1-D float64 array, plus where each row came from."""

    def __init__(self, columns: dict[str, np.ndarray], scalars: dict[str, float], row_label):
        self.columns = columns
        self.scalars = scalars
        self.row_label = row_label  # callable: sample index (0-based) -> "line 17" / "row 15"


def _read_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise BadInput(f"{path}: no such file") from None
    except IsADirectoryError:
        raise BadInput(f"{path}: is a folder, not a measurement file") from None
    except OSError as exc:
        raise BadInput(f"{path}: cannot read ({exc.strerror or exc})") from None
    if b"\x00" in raw:
        raise BadInput(f"{path}: not a text (CSV) file (binary content); use .csv, .npz or .mat")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def _split_quoted_ws(line: str) -> list[str]:
    """Split on runs of whitespace, honouring double quotes around a field."""
    out: list[str] = []
    for m in re.finditer(r'"((?:[^"]|"")*)"|(\S+)', line):
        out.append(m.group(1).replace('""', '"') if m.group(1) is not None else m.group(2))
    return out


def _detect_separator(header: str) -> str | None:
    """The separator used in the header line: tab, ';' or ',' (outside quotes), else None (whitespace)."""
    unquoted = re.sub(r'"(?:[^"]|"")*"', "", header)
    for sep in ("\t", ";", ","):
        if sep in unquoted:
            return sep
    return None


def _split_line(line: str, sep: str | None) -> list[str]:
    if sep is None:
        return _split_quoted_ws(line)
    cells = next(csv.reader([line], delimiter=sep, quotechar='"', skipinitialspace=True))
    return [c.strip() for c in cells]


def _parse_number(text: str, sep: str | None) -> float:
    try:
        return float(text)
    except ValueError:
        if sep != "," and "," in text and "." not in text:  # decimal comma (e.g. "1,5;2,25")
            return float(text.replace(",", "."))
        raise


def _read_csv(path: Path) -> _Columns:
    text = _read_text(path)
    lines = text.splitlines()
    body: list[tuple[int, str]] = []
    for number, line in enumerate(lines, start=1):
        stripped = line.strip()
        if not stripped or stripped[0] in "#%":
            continue
        body.append((number, line.rstrip("\r\n")))
    if not body:
        raise BadInput(f"{path}: no header row (the file is empty or holds only comments)")
    header_line_no, header_line = body[0]
    sep = _detect_separator(header_line)
    try:
        names = _split_line(header_line, sep)
    except csv.Error as exc:
        raise BadInput(f"{path}: line {header_line_no}: cannot read the header ({exc})") from None
    while names and names[-1] == "":
        names.pop()
    if not names:
        raise BadInput(f"{path}: line {header_line_no}: the header row names no columns")
    for k, name in enumerate(names):
        if name == "":
            raise BadInput(f"{path}: line {header_line_no}: column {k + 1} of the header has no name")
        try:
            float(name)
        except ValueError:
            pass
        else:
            raise BadInput(f"{path}: line {header_line_no}: the first row is not a header "
                           f"(column {k + 1} is the number {name!r}); add a row of column names")
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise BadInput(f"{path}: line {header_line_no}: column {name!r} appears twice in the header")
        seen.add(name)
    n_col = len(names)
    rows = body[1:]
    data = np.empty((len(rows), n_col), dtype=np.float64)
    line_numbers = np.empty(len(rows), dtype=np.int64)
    for i, (number, line) in enumerate(rows):
        try:
            cells = _split_line(line, sep)
        except csv.Error as exc:
            raise BadInput(f"{path}: line {number}: cannot split the row ({exc})") from None
        while len(cells) > n_col and cells[-1] == "":
            cells.pop()
        if len(cells) != n_col:
            raise BadInput(f"{path}: line {number} (data row {i + 1}): {len(cells)} cells but the header "
                           f"has {n_col} columns (unequal column lengths)")
        for j, cell in enumerate(cells):
            if cell == "":
                raise BadInput(f"{path}: line {number} (data row {i + 1}), column {names[j]!r}: empty cell")
            try:
                data[i, j] = _parse_number(cell, sep)
            except ValueError:
                raise BadInput(f"{path}: line {number} (data row {i + 1}), column {names[j]!r}: "
                               f"{cell[:40]!r} is not a number") from None
        line_numbers[i] = number
    columns = {name: data[:, j] for j, name in enumerate(names)}

    def row_label(i: int) -> str:
        return f"line {int(line_numbers[i])} (data row {i + 1})"

    return _Columns(columns, {}, row_label)


def _split_variables(path: Path, variables: dict[str, object]) -> _Columns:
    """Turn named arrays (npz/mat) into columns (1-D numeric) and scalars (size-1 numeric)."""
    columns: dict[str, np.ndarray] = {}
    scalars: dict[str, float] = {}
    for name, value in variables.items():
        arr = np.asarray(value)
        if arr.dtype.kind not in "biuf":
            continue  # strings (a `note`), structs, cells: not signals
        if arr.size == 1:
            scalars[name] = float(arr.reshape(()))
            continue
        if arr.ndim == 2 and 1 in arr.shape:
            arr = arr.reshape(-1)
        if arr.ndim != 1:
            raise BadInput(f"{path}: variable {name!r} has shape {arr.shape}; each variable must be one "
                           f"column (N, N x 1 or 1 x N)")
        columns[name] = arr.astype(np.float64)
    lengths = {name: col.shape[0] for name, col in columns.items()}
    if len(set(lengths.values())) > 1:
        desc = ", ".join(f"{n}={m}" for n, m in lengths.items())
        raise BadInput(f"{path}: columns have unequal lengths ({desc})")

    def row_label(i: int) -> str:
        return f"row {i} (0-based sample index)"

    return _Columns(columns, scalars, row_label)


def _read_npz(path: Path) -> _Columns:
    try:
        with np.load(path, allow_pickle=False) as z:
            variables = {name: z[name] for name in z.files}
    except FileNotFoundError:
        raise BadInput(f"{path}: no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise BadInput(f"{path}: not a readable .npz file ({type(exc).__name__}: {str(exc)[:80]})") from None
    return _split_variables(path, variables)


def _read_mat(path: Path) -> _Columns:
    import scipy.io

    if not path.exists():
        raise BadInput(f"{path}: no such file")
    try:
        raw = scipy.io.loadmat(str(path), squeeze_me=False)
    except NotImplementedError:
        raise BadInput(f"{path}: MATLAB v7.3 (HDF5) files are not supported; save with -v7 or as .npz") from None
    except Exception as exc:  # scipy raises many kinds on a damaged file
        raise BadInput(f"{path}: not a readable .mat file ({type(exc).__name__}: {str(exc)[:80]})") from None
    variables = {k: v for k, v in raw.items() if not k.startswith("__")}
    return _split_variables(path, variables)


def _read_any(path: Path) -> _Columns:
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return _read_npz(path)
    if suffix == ".mat":
        return _read_mat(path)
    return _read_csv(path)


# ----------------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------------

def _numbered(names, pattern: re.Pattern) -> list[str]:
    found = [(int(m.group(1)), n) for n in names if (m := pattern.match(n))]
    return [n for _, n in sorted(found)]


def _pick(path: Path, cols: _Columns, wanted: list[str] | None, pattern: re.Pattern, role: str,
          option: str) -> list[str]:
    available = ", ".join(cols.columns) or "none"
    if wanted is None:
        names = _numbered(cols.columns, pattern)
        if not names:
            default = pattern.pattern[1:-1].replace("(\\d+)", "<digits>")
            raise BadInput(f"{path}: no {role} columns (by default named {default}); "
                           f"name them with {option} (columns: {available})")
        return names
    if isinstance(wanted, str):
        wanted = [w.strip() for w in wanted.split(",") if w.strip()]
    if not wanted:
        raise BadInput(f"{path}: {option} names no column (columns: {available})")
    for name in wanted:
        if name not in cols.columns:
            hint = ""
            if name in cols.scalars:
                hint = " (it is a scalar, not a column)"
            raise BadInput(f"{path}: no column {name!r} for {option}{hint} (columns: {available})")
    if len(set(wanted)) != len(wanted):
        raise BadInput(f"{path}: {option} names a column twice ({', '.join(wanted)})")
    return list(wanted)


def _check_finite(path: Path, cols: _Columns, names: list[str]) -> None:
    for name in names:
        col = cols.columns[name]
        bad = ~np.isfinite(col)
        if bad.any():
            i = int(np.argmax(bad))
            raise BadInput(f"{path}: column {name!r}, {cols.row_label(i)}: value {col[i]} is not finite "
                           f"(NaN or inf); first bad row")


def _fs_from_time(path: Path, cols: _Columns) -> float:
    t = cols.columns["t"]
    _check_finite(path, cols, ["t"])
    if t.shape[0] < 2:
        raise BadInput(f"{path}: column 't' has {t.shape[0]} sample(s); at least 2 are needed for a sampling rate")
    dt = np.diff(t)
    nonpos = dt <= 0
    if nonpos.any():
        i = int(np.argmax(nonpos)) + 1
        raise BadInput(f"{path}: column 't', {cols.row_label(i)}: time {t[i]!r} does not increase "
                       f"(previous {t[i - 1]!r})")
    step = (t[-1] - t[0]) / (t.shape[0] - 1)
    tol = max(0.02 * step, 8 * np.finfo(np.float32).eps * float(np.max(np.abs(t))))
    off = np.abs(dt - step) > tol
    if off.any():
        i = int(np.argmax(off)) + 1
        raise BadInput(f"{path}: column 't', {cols.row_label(i)}: time step {dt[i - 1]:.6g} s differs from the "
                       f"mean step {step:.6g} s (non-uniform sampling)")
    return float(1.0 / step)


def _check_fs(path: Path, fs: float, source: str) -> float:
    if not (isinstance(fs, (int, float, np.floating, np.integer)) and math.isfinite(float(fs)) and fs > 0):
        raise BadInput(f"{path}: sampling rate {fs!r} from {source} is not a positive number of Hz")
    return float(fs)


def load_measurement(path, inputs: list[str] | None = None, outputs: list[str] | None = None,
                     fs_hz: float | None = None, min_samples: int = 1) -> Measurement:
    """Read a measurement file.

    Args:
        path: a ``.csv`` (or other text), ``.npz`` or ``.mat`` file.
        inputs / outputs: column names (a list, or one comma-separated string); None: the columns
            named ``x<digits>`` / ``d<digits>``.
        fs_hz: sampling rate in Hz, used when the file has no ``t`` column (``--fs``).
        min_samples: refuse records with fewer samples than this.

    Returns:
        Measurement with inputs (T, n_in) and outputs (T, n_out), float64 volts.

    Raises:
        BadInput: one line naming the file and the column / row / option at fault.
    """
    p = Path(path)
    cols = _read_any(p)
    if not cols.columns:
        raise BadInput(f"{p}: no columns (no numeric variable with more than one sample)")
    in_names = _pick(p, cols, inputs, _INPUT_RE, "input", "--inputs")
    out_names = _pick(p, cols, outputs, _OUTPUT_RE, "output", "--outputs")
    both = [n for n in in_names if n in out_names]
    if both:
        raise BadInput(f"{p}: column {both[0]!r} is named both as an input and as an output")
    _check_finite(p, cols, in_names + out_names)

    if "t" in cols.columns:
        fs = _fs_from_time(p, cols)
        if fs_hz is not None:
            given = _check_fs(p, fs_hz, "--fs")
            if abs(given - fs) > 1e-3 * fs:
                raise BadInput(f"{p}: --fs {given:g} Hz disagrees with the time column 't' ({fs:.6g} Hz); "
                               f"drop --fs or fix 't'")
    elif fs_hz is not None:
        fs = _check_fs(p, fs_hz, "--fs")
    elif "fs" in cols.scalars:
        fs = _check_fs(p, cols.scalars["fs"], "the variable 'fs'")
    else:
        raise BadInput(f"{p}: no sampling rate: the file has no column 't' and no scalar 'fs'; give --fs HZ")

    n = next(iter(cols.columns.values())).shape[0]
    if n < max(1, int(min_samples)):
        raise BadInput(f"{p}: the record has {n} samples; at least {int(min_samples)} are needed")
    return Measurement(
        path=str(p),
        inputs=np.stack([cols.columns[n_] for n_ in in_names], axis=1).astype(np.float64),
        outputs=np.stack([cols.columns[n_] for n_ in out_names], axis=1).astype(np.float64),
        input_names=list(in_names),
        output_names=list(out_names),
        fs_hz=float(fs),
    )


# ----------------------------------------------------------------------------------------------
# saving
# ----------------------------------------------------------------------------------------------

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-\[\]]*$")


def save_measurement(path, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray], fs_hz: float,
                     header: str = "") -> None:
    """Write a measurement atomically as ``.npz`` or ``.csv`` (chosen by the suffix).

    ``.npz``: one float32 array per column, a scalar ``fs`` and a string ``note`` holding ``header``.
    ``.csv``: a ``t`` column (seconds) then the columns, with ``header`` as ``# `` comment lines on top.

    Args:
        inputs / outputs: name -> (T,) array in volts, all of the same length T.
        fs_hz: sampling rate in Hz.
        header: free text (e.g. the command that made the file).
    """
    p = Path(path)
    if not (math.isfinite(float(fs_hz)) and fs_hz > 0):
        raise BadInput(f"{p}: fs_hz={fs_hz!r} is not a positive number of Hz")
    cols: dict[str, np.ndarray] = {}
    for role, group in (("input", inputs), ("output", outputs)):
        for name, value in group.items():
            if not _NAME_RE.match(name) or name in _RESERVED:
                raise BadInput(f"{p}: {role} name {name!r} is not allowed (letters, digits, _ . - [ ]; "
                               f"not t, fs or note)")
            if name in cols:
                raise BadInput(f"{p}: column {name!r} given twice")
            arr = np.asarray(value, dtype=np.float64)
            if arr.ndim != 1:
                raise BadInput(f"{p}: column {name!r} has shape {arr.shape}; expected (T,)")
            cols[name] = arr
    if not cols:
        raise BadInput(f"{p}: nothing to save (no columns)")
    lengths = {n: a.shape[0] for n, a in cols.items()}
    if len(set(lengths.values())) != 1:
        raise BadInput(f"{p}: columns have unequal lengths ({', '.join(f'{n}={m}' for n, m in lengths.items())})")
    for name, arr in cols.items():
        bad = ~np.isfinite(arr)
        if bad.any():
            raise BadInput(f"{p}: column {name!r}, row {int(np.argmax(bad))}: value is not finite")
    n = next(iter(lengths.values()))
    suffix = p.suffix.lower()
    if suffix == ".npz":
        buf = io.BytesIO()
        np.savez_compressed(buf, fs=np.float64(fs_hz), note=np.str_(header),
                            **{k: v.astype(np.float32) for k, v in cols.items()})
        with atomic_path(p) as tmp:
            tmp.write_bytes(buf.getvalue())
    elif suffix == ".mat":
        import scipy.io

        with atomic_path(p) as tmp:
            scipy.io.savemat(str(tmp), {"fs": float(fs_hz), "note": header,
                                        **{k: v.reshape(-1, 1) for k, v in cols.items()}})
    else:
        t = np.arange(n) / float(fs_hz)
        out = io.StringIO()
        for line in header.splitlines():
            out.write(f"# {line}\n")
        out.write(",".join(["t", *cols]) + "\n")
        block = np.column_stack([t, *cols.values()])
        np.savetxt(out, block, delimiter=",", fmt="%.10g")
        atomic_write_text(p, out.getvalue())
