"""The ``--report DIR`` of ``avcbench diagnose``: a markdown page (NMSE per output before and after each
step, the evidence for each effect) and PNG figures (residual spectrum before and after, correlation
functions of the residual with their confidence bounds). Every file is written atomically."""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import scipy.signal
import scipy.stats

from plants.diagnose.loop import Diagnosis
from plants.fileio import atomic_write_bytes, atomic_write_text, make_folder


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def _spectrum_figure(diag: Diagnosis):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = diag.record
    first, last = diag.steps[0], diag.steps[-1]
    n = first.residual_val.shape[0]
    nper = int(min(4096, 2 ** int(np.floor(np.log2(max(64, n // 8))))))
    n_out = rec.Y.shape[1]
    fig, axes = plt.subplots(n_out, 1, figsize=(8, 2.4 * n_out), squeeze=False, sharex=True)
    for o in range(n_out):
        ax = axes[o, 0]
        for step, label in ((first, "before (baseline)"), (last, f"after ({len(diag.steps) - 1} effect(s))")):
            f, p = scipy.signal.welch(step.residual_val[:, o], rec.fs_hz, nperseg=nper)
            ax.semilogy(f, p, label=label, lw=0.9)
        f, p = scipy.signal.welch(rec.Y[rec.val, o], rec.fs_hz, nperseg=nper)
        ax.semilogy(f, p, label="output", lw=0.6, color="0.6")
        ax.set_ylabel(f"{rec.output_names[o]} [V$^2$/Hz]")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("frequency [Hz]")
    fig.suptitle("Validation residual spectrum (Welch)")
    return fig


def _correlation_figure(diag: Diagnosis, taps: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = diag.record
    n_out, n_in = rec.Y.shape[1], rec.U.shape[1]
    max_lag = int(min(4 * taps, rec.T - rec.n_est - 1))
    lags = np.arange(0, max_lag + 1)
    fig, axes = plt.subplots(n_out, 2, figsize=(10, 2.4 * n_out), squeeze=False)
    z = scipy.stats.norm.isf(0.005)
    for o in range(n_out):
        for step, label in ((diag.steps[0], "before"), (diag.steps[-1], "after")):
            r = step.residual_val[:, o] - step.residual_val[:, o].mean()
            nrm = np.sum(r * r) or 1.0
            acf = scipy.signal.correlate(r, r, mode="full", method="fft")[r.size - 1:][: max_lag + 1] / nrm
            axes[o, 0].plot(lags[1:], acf[1:], lw=0.8, label=label)
            best = None
            for i in range(n_in):
                u = rec.U[rec.val, i] - rec.U[rec.val, i].mean()
                c = scipy.signal.correlate(r, u, mode="full", method="fft")[r.size - 1:][: max_lag + 1]
                c = c / np.sqrt(nrm * np.sum(u * u))
                if best is None or np.max(np.abs(c)) > np.max(np.abs(best[1])):
                    best = (i, c)
            axes[o, 1].plot(lags, best[1], lw=0.8, label=f"{label}: x = {rec.input_names[best[0]]}")
        n = diag.steps[0].residual_val.shape[0]
        for ax in axes[o]:
            ax.axhline(z / np.sqrt(n), color="k", ls=":", lw=0.7)
            ax.axhline(-z / np.sqrt(n), color="k", ls=":", lw=0.7, label="99 % bound (white)")
            ax.axvline(taps, color="r", ls="--", lw=0.6)
            ax.legend(fontsize=7)
        axes[o, 0].set_ylabel(rec.output_names[o])
    axes[0, 0].set_title("residual autocorrelation")
    axes[0, 1].set_title("residual / input cross-correlation (strongest input)")
    axes[-1, 0].set_xlabel("lag [samples]")
    axes[-1, 1].set_xlabel("lag [samples] (red: end of the model window)")
    return fig


def write_report(diag: Diagnosis, out_dir, source: str, taps: int, command: str = "") -> list[Path]:
    """Write ``report.md``, ``diagnose.json``, ``residual_spectrum.png`` and ``correlations.png`` under
    ``out_dir``; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = make_folder(out_dir, "--report")
    doc = diag.doc
    names = doc["outputs"]
    lines = [f"# diagnose: {source}", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    lines += [f"{doc['samples']} samples at {doc['fs']:g} Hz; inputs {', '.join(doc['inputs'])}; outputs "
              f"{', '.join(names)}. Baseline: least-squares FIR of {taps} taps. Estimation part: the first "
              f"{doc['split']['estimate']} samples; every NMSE below is on the last {doc['split']['validate']} "
              f"(validation) samples, as a fraction.", "",
              "## NMSE per output, step by step", "",
              "| step | " + " | ".join(names) + " |", "|---|" + "---|" * len(names),
              "| baseline | " + " | ".join(f"{v:.4g}" for v in doc["nmse_before"]) + " |"]
    for k, e in enumerate(doc["effects"], start=1):
        where = e.get("input") or ",".join(e.get("channels", []))
        lines.append(f"| +{e['kind']} ({where}) | " + " | ".join(f"{v:.4g}" for v in e["nmse_after"]) + " |")
    lines += ["", "## Effects", ""]
    if not doc["effects"]:
        lines += ["No effect: no residual test was significant, or no candidate effect lowered the "
                  "validation error significantly.", ""]
    for k, e in enumerate(doc["effects"], start=1):
        ev = e["evidence"]
        lines += [f"### {k}. {e['kind']}", "",
                  f"- acts on: {('input ' + e['input']) if 'input' in e else 'outputs ' + ', '.join(e.get('channels', []))}",
                  f"- parameters: {json.dumps(e['params'])}",
                  f"- evidence: test `{ev['test']}`, statistic {ev['statistic']:.4g} > threshold "
                  f"{ev['threshold']:.4g} (p = {ev['p_value']:.3g}, level {ev['alpha']:.3g})",
                  f"- validation gain: z = {ev['validation_gain_z']:.3g} (needed {ev['validation_gain_threshold']:.3g})",
                  f"- all evidence: `{json.dumps(ev)}`", ""]
    last = diag.steps[-1]
    still = sorted((t for t in last.tests if t.significant), key=lambda t: t.p_value)[:8]
    lines += ["## Tests still significant at the end", ""]
    lines += [f"- `{t.name}` output {names[t.output] if t.output is not None else '-'}"
              f"{(' input ' + doc['inputs'][t.input]) if t.input is not None else ''}: "
              f"{t.statistic:.4g} > {t.threshold:.4g}" for t in still] or ["- none"]
    lines += ["", "## Figures", "", "![residual spectrum](residual_spectrum.png)", "",
              "![correlations](correlations.png)", ""]
    written = []
    for name, fig in (("residual_spectrum.png", _spectrum_figure(diag)),
                      ("correlations.png", _correlation_figure(diag, taps))):
        data = _png(fig)
        plt.close(fig)
        atomic_write_bytes(out / name, data)
        written.append(out / name)
    atomic_write_text(out / "diagnose.json", json.dumps(doc, indent=2) + "\n")
    atomic_write_text(out / "report.md", "\n".join(lines))
    return written + [out / "diagnose.json", out / "report.md"]
