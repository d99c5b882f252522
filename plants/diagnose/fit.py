"""Linear-in-parameters models built from regressor blocks, fitted by least squares on the estimation
part of a record and evaluated on its validation part.

A model predicts every output ``o`` as ``baseline_o(t) + sum_b X_b,o(t) @ theta_b,o``. Each block ``b``
turns the record into a few columns: a finite impulse response (FIR) of an input or of a static function
of an input (the baseline and the input-side effects), a resonator filter of an input, a tone, an offset,
a static function of an earlier model's prediction (output-side effects), or an FIR of a static function
of the *past output* (feedback-side effects: a restoring force that acts inside the dynamics).

Feedback blocks are fitted series-parallel (with the measured past output as regressor) but always
*evaluated* on the validation part by free-run simulation: the model's own past prediction is fed
back, so their validation error is an honest output (simulation) error, like every other block's.

Shapes: the record holds ``U`` (T, n_in) and ``Y`` (T, n_out) in volts; ``n_est`` samples estimate,
the rest validate. Columns are computed over the whole record (lags reach into the estimation part's
inputs from the validation part, which is legitimate: inputs are known), then sliced.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.signal
from numpy.lib.stride_tricks import sliding_window_view


@dataclass
class Record:
    """The data a model sees. U: (T, n_in) inputs, Y: (T, n_out) outputs, volts; fs_hz; n_est: samples
    used for estimation (the first ones); baseline: (T, n_out) a prior prediction added to every model
    (zeros for the FIR baseline)."""

    U: np.ndarray
    Y: np.ndarray
    fs_hz: float
    n_est: int
    baseline: np.ndarray
    input_names: list[str]
    output_names: list[str]

    @property
    def T(self) -> int:
        return int(self.U.shape[0])

    @property
    def est(self) -> slice:
        return slice(0, self.n_est)

    @property
    def val(self) -> slice:
        return slice(self.n_est, self.T)


def _lagged(s: np.ndarray, start: int, ntaps: int) -> np.ndarray:
    """Columns s(t - start), ..., s(t - start - ntaps + 1) for t = 0..T-1 (zeros before t = 0): (T, ntaps)."""
    pad = np.concatenate([np.zeros(start + ntaps - 1), s])
    win = sliding_window_view(pad, ntaps)[: s.shape[0]]  # win[t, j] = s(t - start - ntaps + 1 + j)
    return win[:, ::-1]


def _transform(x: np.ndarray, how: str, level: float | None = None) -> np.ndarray:
    if how == "lin":
        return x
    if how == "sq":
        return x * x
    if how == "cube":
        return x * x * x
    if how == "clip":
        return np.clip(x, -level, level)
    raise ValueError(how)


@dataclass(frozen=True)
class Block:
    """One group of regressor columns. ``out`` is None for a block shared by every output, else the
    output index it belongs to. ``key`` identifies the block (for caching)."""

    kind: str                     # fir | resonator | tone | offset | static | feedback
    inp: int | None = None        # input index (fir, resonator)
    out: int | None = None        # output index (static, feedback); None: shared
    how: str = "lin"              # lin | sq | cube | clip
    start: int = 0                # first lag (fir; 1 for feedback)
    ntaps: int = 1
    level: float | None = None    # clip level in volts (saturation)
    freq_hz: float | None = None  # resonator / tone frequency
    damping: float | None = None  # resonator damping ratio
    tag: str = ""                 # distinguishes static blocks built on different base predictions
    base: np.ndarray | None = field(default=None, compare=False, hash=False, repr=False)  # (T,) static

    @property
    def key(self) -> tuple:
        return (self.kind, self.inp, self.out, self.how, self.start, self.ntaps, self.level, self.freq_hz,
                self.damping, self.tag)

    @property
    def feedback(self) -> bool:
        return self.kind == "feedback"

    def source(self, rec: Record) -> np.ndarray:
        """The (T,) signal whose lags form the columns, scaled to unit RMS on the estimation part."""
        if self.kind in ("fir", "resonator"):
            s = _transform(rec.U[:, self.inp], self.how, self.level)
        elif self.kind == "feedback":
            s = _transform(rec.Y[:, self.out] - rec.baseline[:, self.out], self.how)
        elif self.kind == "static":
            s = _transform(self.base, self.how)
        else:
            raise ValueError(self.kind)
        # powers keep their mean: an even nonlinearity's DC shift is part of the effect
        if self.kind == "resonator":
            w0 = 2 * np.pi * self.freq_hz / rec.fs_hz
            r = np.exp(-self.damping * w0)
            wd = w0 * np.sqrt(max(1e-12, 1 - self.damping ** 2))
            s = scipy.signal.lfilter([1.0], [1.0, -2 * r * np.cos(wd), r * r], s)
        rms = float(np.sqrt(np.mean(s[rec.est] ** 2))) or 1.0
        return s / rms

    def columns(self, rec: Record) -> np.ndarray:
        """(T, q) regressor columns over the whole record."""
        if self.kind == "tone":
            n = np.arange(rec.T) / rec.fs_hz
            return np.column_stack([np.sin(2 * np.pi * self.freq_hz * n), np.cos(2 * np.pi * self.freq_hz * n)])
        if self.kind == "offset":
            return np.column_stack([np.ones(rec.T), (np.arange(rec.T) - rec.n_est / 2) / rec.T])
        return _lagged(self.source(rec), self.start, self.ntaps)


class Fitter:
    """Least squares over blocks with cached Gram matrices on the estimation part (each pair of blocks
    is multiplied once, whatever the number of candidate models tried)."""

    max_cache_bytes = 400 * 2 ** 20

    def __init__(self, rec: Record):
        self.rec = rec
        self._cols: dict[tuple, np.ndarray] = {}
        self._cols_bytes = 0
        self._gram: dict[tuple, np.ndarray] = {}
        self._xty: dict[tuple, np.ndarray] = {}
        self._bases: dict[tuple, tuple] = {}
        self.target = rec.Y - rec.baseline

    def cols(self, b: Block) -> np.ndarray:
        c = self._cols.get(b.key)
        if c is None:
            c = np.ascontiguousarray(b.columns(self.rec))
            if self._cols_bytes + c.nbytes > self.max_cache_bytes:
                self._cols.clear()
                self._cols_bytes = 0
            self._cols[b.key] = c
            self._cols_bytes += c.nbytes
        return c

    def gram(self, a: Block, b: Block) -> np.ndarray:
        k = (a.key, b.key)
        g = self._gram.get(k)
        if g is None:
            e = self.rec.est
            g = self.cols(a)[e].T @ self.cols(b)[e]
            self._gram[k] = g
            self._gram[(b.key, a.key)] = g.T
        return g

    def xty(self, b: Block, o: int) -> np.ndarray:
        k = (b.key, o)
        v = self._xty.get(k)
        if v is None:
            e = self.rec.est
            v = self.cols(b)[e].T @ self.target[e, o]
            self._xty[k] = v
        return v

    def _base(self, blocks: list[Block], o: int):
        """Cholesky factor, coefficients and normalised SSE of the fit of output o on ``blocks``."""
        key = (tuple(b.key for b in blocks), o)
        hit = self._bases.get(key)
        if hit is not None:
            return hit
        bl = [b for b in blocks if b.out is None or b.out == o]
        e = self.rec.est
        yty = float(self.target[e, o] @ self.target[e, o])
        if not bl:
            hit = (bl, None, np.zeros(0), yty)
        else:
            G = np.block([[self.gram(a, b) for b in bl] for a in bl])
            v = np.concatenate([self.xty(b, o) for b in bl])
            G = G + (1e-9 * float(np.trace(G)) / G.shape[0] + 1e-300) * np.eye(G.shape[0])
            cf = scipy.linalg.cho_factor(G, check_finite=False)
            theta = scipy.linalg.cho_solve(cf, v, check_finite=False)
            hit = (bl, cf, theta, yty - float(v @ theta))
        if len(self._bases) > 256:
            self._bases.clear()
        self._bases[key] = hit
        return hit

    def sse(self, base: list[Block], extra: Block) -> float:
        """Estimation-part SSE, normalised by each output's variance and summed over outputs, of the
        fit on ``base + [extra]`` (``extra`` shared by all outputs), by a Schur-complement update of
        the fit on ``base`` (which is factorised once and cached)."""
        e = self.rec.est
        total = 0.0
        zz = self.gram(extra, extra)
        for o in range(self.rec.Y.shape[1]):
            bl, cf, theta, sse0 = self._base(base, o)
            zy = self.xty(extra, o)
            if bl:
                xz = np.concatenate([self.gram(b, extra) for b in bl], axis=0)
                w = zy - xz.T @ theta
                S = zz - xz.T @ scipy.linalg.cho_solve(cf, xz, check_finite=False)
            else:
                w, S = zy, zz
            S = S + (1e-9 * float(np.trace(S)) / S.shape[0] + 1e-300) * np.eye(S.shape[0])
            try:
                red = float(w @ scipy.linalg.solve(S, w, assume_a="pos", check_finite=False))
            except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
                red = 0.0
            var = float(np.var(self.target[e, o])) * (e.stop - e.start) + 1e-300
            total += max(sse0 - red, 0.0) / var
        return total

    def fit(self, blocks: list[Block]) -> "Model":
        coefs: list[dict[tuple, np.ndarray]] = []
        for o in range(self.rec.Y.shape[1]):
            bl = [b for b in blocks if b.out is None or b.out == o]
            if not bl:
                coefs.append({})
                continue
            G = np.block([[self.gram(a, b) for b in bl] for a in bl])
            v = np.concatenate([self.xty(b, o) for b in bl])
            ridge = 1e-9 * float(np.trace(G)) / G.shape[0] + 1e-300
            G = G + ridge * np.eye(G.shape[0])
            try:
                theta = scipy.linalg.solve(G, v, assume_a="pos", check_finite=False)
            except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
                theta = np.linalg.lstsq(G, v, rcond=None)[0]
            split = np.cumsum([self.gram(b, b).shape[0] for b in bl])[:-1]
            coefs.append({b.key: th for b, th in zip(bl, np.split(theta, split))})
        return Model(list(blocks), coefs)


@dataclass
class Model:
    """Blocks and, per output, a coefficient vector per block key."""

    blocks: list[Block]
    coefs: list[dict[tuple, np.ndarray]]

    def predict(self, fitter: Fitter, rows: slice, simulate: bool = True) -> np.ndarray:
        """Prediction (len(rows), n_out) in volts. With feedback blocks and ``simulate``, the past output
        in their regressors is the model's own prediction within ``rows`` (free run), measured before."""
        rec = fitter.rec
        n_out = rec.Y.shape[1]
        out = rec.baseline[rows].copy()
        for o in range(n_out):
            fb = []
            for b in self.blocks:
                th = self.coefs[o].get(b.key)
                if th is None:
                    continue
                if b.feedback and simulate:
                    fb.append((b, th))
                else:
                    out[:, o] += fitter.cols(b)[rows] @ th
            if fb:
                out[:, o] = _simulate_feedback(rec, o, rows, out[:, o], fb, fitter)
        return out


def _simulate_feedback(rec: Record, o: int, rows: slice, drive: np.ndarray, fb, fitter: Fitter) -> np.ndarray:
    """Free-run y(t) = drive(t) + sum_b sum_k th_b[k] f_b(y(t - 1 - k)) over ``rows``, with f_b the
    block's normalised static function of the output; history before ``rows`` is the measurement."""
    start, stop = rows.start, rows.stop
    L = max(b.ntaps for b, _ in fb)
    meas = rec.Y[:, o] - rec.baseline[:, o]
    est = rec.est
    funcs = []
    for b, th in fb:
        raw = _transform(meas, b.how)
        mean = 0.0
        rms = float(np.sqrt(np.mean((raw[est] - mean) ** 2))) or 1.0
        w = np.zeros(L)
        w[: b.ntaps] = th
        funcs.append((b.how, mean, rms, w[::-1].copy()))  # w reversed: dot with history oldest..newest
    hist = np.zeros(L + (stop - start))
    lo = max(0, start - L)
    hist[L - (start - lo): L] = meas[lo:start]
    y = np.empty(stop - start)
    bound = 1e3 * (np.max(np.abs(meas)) + 1e-12)
    base = rec.baseline[rows, o]
    for t in range(stop - start):
        h = hist[t: t + L]
        acc = drive[t]
        for how, mean, rms, w in funcs:
            acc += (_transform(h, how) - mean) @ w / rms
        if not abs(acc) < bound:
            y[t:] = np.nan
            break
        hist[L + t] = acc - base[t]
        y[t] = acc
    return y


def nmse(y: np.ndarray, yhat: np.ndarray) -> np.ndarray:
    """Per-column normalised mean squared error sum(e^2) / sum((y - mean y)^2), a fraction; inf if the
    prediction is not finite."""
    e = y - yhat
    den = np.sum((y - y.mean(axis=0)) ** 2, axis=0)
    with np.errstate(invalid="ignore", over="ignore"):
        num = np.sum(e * e, axis=0)
    num = np.where(np.isfinite(num), num, np.inf)
    return num / np.where(den > 0, den, 1.0)
