"""The paper's table layouts (Tables 1-8) as text / markdown."""
from __future__ import annotations

import numpy as np

from plants.scenarios import PAPER_SIM1_PEAK_RED_PCT, PAPER_SIM1_RMS_RED_PCT


def _fmt(v, spec=".2f"):
    return "n/a" if v is None else format(v, spec)


def rms_table(result: dict, markdown: bool = False) -> str:
    """Table 1 layout: RMS (V) per sensor, uncontrolled -> controlled, reduction."""
    r = result["rms"]
    rows = [("sensor", "uncontrolled (V)", "controlled (V)", "reduction")]
    for s in range(len(r["uncontrolled"])):
        rows.append((str(s + 1), _fmt(r["uncontrolled"][s], ".4f"), _fmt(r["controlled"][s], ".4f"),
                     _fmt(r["reduction_pct"][s]) + " %"))
    return _render(rows, markdown)


def peak_table(result: dict, markdown: bool = False) -> str:
    """Table 2 layout: PSD-peak reduction per sensor (rows) and tone (columns)."""
    peaks = result["psd_peaks"]
    freqs = sorted({p["freq_hz"] for p in peaks}) if len({p["sensor"] for p in peaks}) < len(peaks) else None
    sensors = sorted({p["sensor"] for p in peaks})
    if freqs:
        rows = [("sensor",) + tuple(f"{f:g} Hz" for f in freqs)]
        for s in sensors:
            by_f = {p["freq_hz"]: p["reduction_pct"] for p in peaks if p["sensor"] == s}
            rows.append((str(s),) + tuple(_fmt(by_f.get(f)) + " %" for f in freqs))
    else:
        rows = [("sensor", "band peak at", "reduction")]
        for p in peaks:
            rows.append((str(p["sensor"]), f"{p['freq_hz']:.2f} Hz", _fmt(p["reduction_pct"]) + " %"))
    return _render(rows, markdown)


def _render(rows, markdown: bool) -> str:
    if markdown:
        out = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
        out += ["| " + " | ".join(r) + " |" for r in rows[1:]]
        return "\n".join(out)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows)


def format_result(result: dict, markdown: bool = False) -> str:
    """Both tables for one evaluation, with a heading saying what the run is."""
    kind = result.get("kind", "simulation")
    head = (f"{result['controller']} on {result['plant']} ({kind}), scenario {result['scenario']}, seed {result['seed']}, "
            f"{result['seconds']:g} s scored; stable={result['stable']}, actuator peak {result['actuator_max_abs_v']:.3f} V")
    peaks = [p["reduction_pct"] for p in result["psd_peaks"] if p["reduction_pct"] is not None]
    worst = f"worst PSD-peak reduction {min(peaks):.2f} %" if peaks else ""
    sep = "\n\n" if markdown else "\n"
    return sep.join([("**" + head + "**") if markdown else head, "RMS:", rms_table(result, markdown),
                     "PSD peaks (reduction):", peak_table(result, markdown), worst]) + "\n"


def paper_reference_rows() -> dict:
    """The paper's own DDPG numbers (quoted, not measured), Simulation #1 and Experiments #1-#3."""
    return {
        "sim1": {"rms_reduction_pct": list(PAPER_SIM1_RMS_RED_PCT),
                 "peak_reduction_pct": {s + 1: list(row) for s, row in enumerate(PAPER_SIM1_PEAK_RED_PCT)},
                 "worst_peak_pct": min(min(row) for row in PAPER_SIM1_PEAK_RED_PCT)},
        "exp1": {"rms_reduction_pct": [66.26, 39.23, 63.78, 45.52], "worst_peak_pct": 47.49},
        "exp2": {"rms_reduction_pct": [69.60, 40.94, 64.35, 51.32], "worst_peak_pct": 24.59},
        "exp3": {"rms_reduction_pct": [55.02, 44.98, 52.28, 32.10], "worst_peak_pct": 52.53},
    }


def worst_peak(result: dict) -> float:
    return float(np.min([p["reduction_pct"] for p in result["psd_peaks"]]))
