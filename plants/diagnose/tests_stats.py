"""Statistical tests on the validation residual of a model.

Every test returns a :class:`TestResult` whose ``p_value`` is already corrected (Bonferroni) for the
lags or frequency bins it scans; the loop then compares it with ``alpha / number_of_tests`` so that
the chance of any false detection on a clean record stays near ``alpha``. Correlation tests use
Bartlett's formula for the variance of a sample cross-correlation between two autocorrelated series,
so that coloured inputs and residuals do not inflate them.

Shapes: residual ``r`` (N,) volts; inputs ``U`` (N, n_in); all signals of the validation part.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.ndimage
import scipy.signal
import scipy.stats


@dataclass
class TestResult:
    """One test: ``name`` (e.g. ``xcorr``), the input / output it concerns, the statistic and the value
    it would have to exceed at the level the loop uses (filled in by :func:`apply_level`), the
    (scan-corrected) p-value, and details (``lag``, ``frequency_hz``...)."""

    name: str
    statistic: float
    p_value: float
    output: int | None = None
    input: int | None = None
    details: dict = field(default_factory=dict)
    threshold: float | None = None
    alpha: float | None = None
    _isf: object = field(default=None, repr=False)  # level -> statistic threshold

    @property
    def significant(self) -> bool:
        return self.alpha is not None and self.p_value <= self.alpha

    def as_evidence(self, input_names, output_names) -> dict:
        ev = {"test": self.name, "statistic": float(self.statistic), "threshold": float(self.threshold),
              "p_value": float(self.p_value), "alpha": float(self.alpha)}
        if self.output is not None:
            ev["output"] = output_names[self.output]
        if self.input is not None:
            ev["input"] = input_names[self.input]
        ev.update({k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in self.details.items()})
        return ev


def apply_level(results: list[TestResult], alpha_total: float) -> float:
    """Bonferroni: each test at ``alpha_total / len(results)``; fills ``alpha`` and ``threshold``."""
    level = alpha_total / max(1, len(results))
    for t in results:
        t.alpha = level
        t.threshold = float(t._isf(level)) if t._isf is not None else float("nan")
    return level


def _acf(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Autocorrelation rho(0..max_lag) of a demeaned series (biased estimator, FFT)."""
    n = x.shape[0]
    f = np.fft.rfft(x, 2 * n)
    c = np.fft.irfft(f * np.conj(f))[: max_lag + 1]
    return c / c[0] if c[0] > 0 else np.zeros(max_lag + 1)


def _xcorr(r: np.ndarray, s: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """rho_rs(k) = sum_t r(t) s(t - k) / (N sd_r sd_s) for the given non-negative lags."""
    n = r.shape[0]
    c = scipy.signal.correlate(r, s, mode="full", method="fft")  # index n-1+k -> sum r(t+k) s(t)
    den = n * r.std() * s.std()
    return c[n - 1 + lags] / den if den > 0 else np.zeros(lags.shape[0])


def _bartlett_sd(r: np.ndarray, s: np.ndarray, m: int) -> float:
    """Standard deviation of a sample cross-correlation of independent series r and s (Bartlett)."""
    n = r.shape[0]
    ar, as_ = _acf(r, m), _acf(s, m)
    return float(np.sqrt(max(1.0, 1 + 2 * np.sum(ar[1:] * as_[1:])) / n))


def _max_z(name, r, s, lags, out, inp, m_bartlett, details=None) -> TestResult:
    rs = r - r.mean()
    ss = s - s.mean()
    rho = _xcorr(rs, ss, lags)
    sd = _bartlett_sd(rs, ss, m_bartlett)
    z = np.abs(rho) / sd
    k = int(np.argmax(z))
    nl = len(lags)
    p = min(1.0, nl * 2 * scipy.stats.norm.sf(z[k]))
    d = {"lag": int(lags[k]), "correlation": float(rho[k]), "bound": float(scipy.stats.norm.isf(0.005) * sd)}
    d.update(details or {})
    return TestResult(name, float(z[k]), float(p), out, inp, d,
                      _isf=lambda a, nl=nl: scipy.stats.norm.isf(a / (2 * nl)))


def ljung_box(r: np.ndarray, out: int, h: int = 20) -> TestResult:
    """Whiteness: Q = N (N + 2) sum_k rho(k)^2 / (N - k), k = 1..h, against chi^2(h)."""
    n = r.shape[0]
    rho = _acf(r - r.mean(), h)[1:]
    q = float(n * (n + 2) * np.sum(rho ** 2 / (n - np.arange(1, h + 1))))
    return TestResult("whiteness", q, float(scipy.stats.chi2.sf(q, h)), out, None, {"lags": h},
                      _isf=lambda a: scipy.stats.chi2.isf(a, h))


def orthogonalise(s: np.ndarray, *basis: np.ndarray) -> np.ndarray:
    """s minus its least-squares projection on the basis signals (and the mean)."""
    A = np.column_stack([np.ones_like(s), *basis])
    return s - A @ np.linalg.lstsq(A, s, rcond=None)[0]


def line_test(r: np.ndarray, U: np.ndarray, fs_hz: float, out: int) -> TestResult:
    """Spectral lines in the residual that no input carries: the Welch PSD (Hann, no overlap, K
    segments) over its running median, at most one per test; p from chi^2(2K), Bonferroni over bins."""
    n = r.shape[0]
    nper = int(min(4096, 2 ** int(np.floor(np.log2(max(64, n // 8))))))
    k_seg = max(1, n // nper)
    f, p_r = scipy.signal.welch(r, fs_hz, window="hann", nperseg=nper, noverlap=0, detrend="constant")
    dof = 2 * k_seg
    med_factor = scipy.stats.chi2.median(dof) / dof

    def ratio(p):
        level = scipy.ndimage.median_filter(p, size=31, mode="nearest")
        return p / np.maximum(level, 1e-300) * med_factor

    rr = ratio(p_r)
    usable = np.ones_like(rr, dtype=bool)
    usable[:3] = False  # DC and the lowest bins belong to the offset / drift test
    usable[-1] = False
    for i in range(U.shape[1]):
        _, p_u = scipy.signal.welch(U[:, i], fs_hz, window="hann", nperseg=nper, noverlap=0)
        ru = ratio(p_u)
        # an input that carries a line there (or within a bin) explains it
        carried = scipy.ndimage.maximum_filter1d((ru * dof > scipy.stats.chi2.isf(1e-3, dof)).astype(float), 3) > 0
        usable &= ~carried
    nb = int(usable.sum())
    if nb == 0:
        return TestResult("line", 0.0, 1.0, out, None, {"frequency_hz": 0.0}, _isf=lambda a: np.inf)
    idx = np.flatnonzero(usable)
    k = idx[int(np.argmax(rr[idx]))]
    stat = float(rr[k])
    p = min(1.0, nb * float(scipy.stats.chi2.sf(stat * dof, dof)))
    return TestResult("line", stat, p, out, None, {"frequency_hz": float(f[k]), "bins": nb},
                      _isf=lambda a, nb=nb: scipy.stats.chi2.isf(a / nb, dof) / dof)


def _newey_west_var(x: np.ndarray, bw: int) -> float:
    """Long-run variance of a demeaned series (Bartlett kernel, bandwidth bw)."""
    n = x.shape[0]
    g = _acf(x, bw) * np.mean(x * x)
    w = 1 - np.arange(1, bw + 1) / (bw + 1)
    return float(max(g[0] + 2 * np.sum(w * g[1:]), 1e-300))


def offset_tests(r: np.ndarray, out: int) -> list[TestResult]:
    """Mean and slow linear drift of the residual, t statistics with Newey-West long-run variance."""
    n = r.shape[0]
    bw = int(np.ceil(4 * (n / 100) ** (2 / 9)))
    tc = (np.arange(n) - (n - 1) / 2) / n
    A = np.column_stack([np.ones(n), tc])
    coef, *_ = np.linalg.lstsq(A, r, rcond=None)
    e = r - A @ coef
    lrv = _newey_west_var(e, bw)
    se_mean = np.sqrt(lrv / n)
    se_slope = np.sqrt(lrv / np.sum(tc ** 2))
    res = []
    for name, c, se in (("mean", coef[0], se_mean), ("drift", coef[1], se_slope)):
        z = abs(float(c)) / se
        res.append(TestResult(name, z, float(min(1.0, 2 * scipy.stats.norm.sf(z))), out, None,
                              {"value": float(c)}, _isf=lambda a: scipy.stats.norm.isf(a / 2)))
    return res


def coherence_test(r: np.ndarray, u: np.ndarray, fs_hz: float, out: int, inp: int) -> TestResult:
    """A narrow band where the residual is coherent with an input (an unmodelled resonance): the
    magnitude-squared coherence over K independent Hann segments, P(C > c) = (1 - c)^(K - 1) under
    independence, Bonferroni over bins."""
    n = r.shape[0]
    nper = int(min(1024, 2 ** int(np.floor(np.log2(max(32, n // 16))))))
    k_seg = max(2, n // nper)
    with np.errstate(invalid="ignore", divide="ignore"):
        f, c = scipy.signal.coherence(r, u, fs_hz, window="hann", nperseg=nper, noverlap=0)
    # an input with no power in a bin (an undriven input: the rig's single-input records) has no
    # coherence to measure there: 0, not NaN
    c = np.nan_to_num(c[1:-1], nan=0.0)
    f = f[1:-1]
    k = int(np.argmax(c))
    nb = c.shape[0]
    p = min(1.0, nb * float((1 - c[k]) ** (k_seg - 1)))
    return TestResult("coherence", float(c[k]), p, out, inp, {"frequency_hz": float(f[k]), "segments": k_seg},
                      _isf=lambda a, nb=nb: 1 - (a / nb) ** (1 / (k_seg - 1)))


def amplitude_variance_test(r: np.ndarray, u: np.ndarray, window: int, out: int, inp: int) -> TestResult:
    """Residual variance conditioned on input amplitude (saturation): correlation of r^2 with the
    input's moving mean square over the model window, Bartlett-corrected."""
    a = scipy.signal.lfilter(np.ones(window) / window, [1.0], u * u)
    q = r * r
    return _max_z("amplitude_variance", q, a, np.array([0]), out, inp, m_bartlett=min(len(r) // 4, 4 * window))


def run_tests(r: np.ndarray, U: np.ndarray, Y: np.ndarray, Yhat: np.ndarray, fs_hz: float, taps: int,
              delay_lags: int) -> list[TestResult]:
    """All residual tests for every output. r, Y, Yhat: (N, n_out); U: (N, n_in); ``taps`` the model
    window; ``delay_lags`` how many lags beyond it the delay test scans."""
    n, n_out = r.shape
    n_in = U.shape[1]
    mb = int(min(n // 4, max(50, 2 * taps + delay_lags)))
    beyond = np.arange(taps, taps + delay_lags)
    within = np.arange(0, taps)
    past = np.arange(1, taps + 1)
    tests: list[TestResult] = []
    nl_inputs = []
    for i in range(n_in):
        u = U[:, i]
        nl_inputs.append((i, orthogonalise(u * u, u), orthogonalise(u ** 3, u)))
    for o in range(n_out):
        ro = r[:, o]
        tests.append(ljung_box(ro, o))
        tests.extend(offset_tests(ro, o))
        tests.append(line_test(ro, U, fs_hz, o))
        for i in range(n_in):
            tests.append(_max_z("xcorr", ro, U[:, i], beyond, o, i, mb))
            tests.append(coherence_test(ro, U[:, i], fs_hz, o, i))
            tests.append(amplitude_variance_test(ro, U[:, i], taps, o, i))
        for i, sq, cu in nl_inputs:
            tests.append(_max_z("input_square", ro, sq, within, o, i, mb))
            tests.append(_max_z("input_cube", ro, cu, within, o, i, mb))
        yh = Yhat[:, o]
        tests.append(_max_z("prediction_square", ro, orthogonalise(yh * yh, yh), np.arange(0, 3), o, None, mb))
        tests.append(_max_z("prediction_cube", ro, orthogonalise(yh ** 3, yh), np.arange(0, 3), o, None, mb))
        y = Y[:, o]
        tests.append(_max_z("output_square", ro, orthogonalise(y * y, y), past, o, None, mb))
        tests.append(_max_z("output_cube", ro, orthogonalise(y ** 3, y), past, o, None, mb))
    return tests
