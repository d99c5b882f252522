"""The paper's evaluation figures (Figures 9-11) for one evaluation, as PNG.

``plot_evaluation(ev, out_dir)`` writes, for batch row ``row`` of a ``bench.evaluate.Evaluation``:

- ``sensors_time.png``: sensors d1..d4 (V) with and without control over a short window just after
  the warm-up (Figure 9);
- ``sensors_psd.png``: their Welch PSDs (``bench.metrics.psd``: the contract's Hann window, 4096-sample
  segments, 50 % overlap, V^2/Hz) over the scored part, 40-70 Hz, log scale, the scenario's tones
  marked (Figure 10);
- ``actuator_drives.png``: the four actuator drives x1..x4 (V) over the same window, with the +-2 V
  hardware limits (Figure 11).

Titles name the controller, plant and scenario, and say "emulated experiment" for runs on the rig
emulator. Files are written atomically (temporary file, then rename).
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

WINDOW_S = 0.5          # length of the time-series window after the warm-up (s)
PSD_BAND_HZ = (40.0, 70.0)
UNCONTROLLED_STYLE = {"color": "0.55", "lw": 0.9, "label": "without control"}
CONTROLLED_STYLE = {"color": "tab:blue", "lw": 0.9, "label": "with control"}


def _title(res: dict, what: str) -> str:
    kind = "emulated experiment" if res.get("kind") == "emulated experiment" or res["plant"] == "rig" else "simulation"
    return f"{what}: {res['controller']} on {res['plant']}, scenario {res['scenario']} ({kind}, seed {res['seed']})"


def _save(fig, path: Path) -> Path:
    from plants.fileio import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    atomic_write_bytes(path, buf.getvalue())
    return path


def plot_evaluation(ev, out_dir, row: int = 0, window_s: float = WINDOW_S) -> list[Path]:
    """Write the three figures of batch row ``row`` of ``ev`` into ``out_dir``; return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from agents.base import DRIVE_LIMIT_V
    from bench import metrics

    res = ev.results[row]
    fs = float(res["fs"])
    n0 = int(ev.warmup_samples)
    unc, ctl = ev.uncontrolled, ev.controlled
    t_total = unc.sensors.shape[1]
    n1 = min(t_total, n0 + max(2, int(round(window_s * fs))))
    t = np.arange(n0, n1) / fs
    out_dir = Path(out_dir)
    paths = []

    # Figure 9: sensors with and without control
    fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True, constrained_layout=True)
    for j, ax in enumerate(axes):
        ax.plot(t, unc.sensors[row, n0:n1, j], **UNCONTROLLED_STYLE)
        ax.plot(t, ctl.sensors[row, n0:n1, j], **CONTROLLED_STYLE)
        ax.set_ylabel(f"d{j + 1} (V)")
        ax.grid(alpha=0.3)
        rr = res["rms"]
        ax.set_title(f"sensor {j + 1}: RMS {rr['uncontrolled'][j]:.4g} V -> {rr['controlled'][j]:.4g} V "
                     f"({rr['reduction_pct'][j]:+.1f} %)" if None not in (rr["controlled"][j], rr["reduction_pct"][j])
                     else f"sensor {j + 1}", fontsize=9, loc="left")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(_title(res, "Sensor signals"), fontsize=10)
    paths.append(_save(fig, out_dir / "sensors_time.png"))
    plt.close(fig)

    # Figure 10: PSDs over the scored part
    f, pu = metrics.psd(unc.sensors[row, n0:], fs)
    _, pc = metrics.psd(np.nan_to_num(ctl.sensors[row, n0:]), fs)
    band = (f >= PSD_BAND_HZ[0]) & (f <= PSD_BAND_HZ[1])
    tones = [p["freq_hz"] for p in res["psd_peaks"] if p["sensor"] == 1]
    tonal = ev_tonal(res)
    fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True, constrained_layout=True)
    floor = 1e-16
    for j, ax in enumerate(axes):
        ax.semilogy(f[band], np.maximum(pu[band, j], floor), **UNCONTROLLED_STYLE)
        ax.semilogy(f[band], np.maximum(pc[band, j], floor), **CONTROLLED_STYLE)
        for k, tone in enumerate(tones):
            ax.axvline(tone, color="tab:red", ls="--", lw=0.7, alpha=0.7,
                       label=("tones" if tonal else "band peak") if k == 0 else None)
        ax.set_ylabel(f"d{j + 1} (V$^2$/Hz)")
        ax.grid(alpha=0.3, which="both")
        ax.set_xlim(*PSD_BAND_HZ)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("frequency (Hz)")
    fig.suptitle(_title(res, "Sensor PSD (Welch, Hann, 4096 samples, 50 % overlap)"), fontsize=10)
    paths.append(_save(fig, out_dir / "sensors_psd.png"))
    plt.close(fig)

    # Figure 11: actuator drives with the hardware limits
    fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True, constrained_layout=True)
    for j, ax in enumerate(axes):
        ax.plot(t, ctl.drives[row, n0:n1, j], color="tab:green", lw=0.9, label="drive")
        for s in (-1, 1):
            ax.axhline(s * DRIVE_LIMIT_V, color="tab:red", ls="--", lw=0.8,
                       label=f"\u00b1{DRIVE_LIMIT_V:g} V limit" if s == 1 else None)
        ax.set_ylim(-1.15 * DRIVE_LIMIT_V, 1.15 * DRIVE_LIMIT_V)
        ax.set_ylabel(f"x{j + 1} (V)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    peak = res.get("actuator_max_abs_v", float(np.max(np.abs(ctl.drives[row, n0:]))) if ctl.drives.size else 0.0)
    fig.suptitle(_title(res, f"Actuator drives (peak {peak:.3g} V, clipped "
                             f"{100 * res.get('clipped_fraction', 0.0):.1f} % of samples)"), fontsize=10)
    paths.append(_save(fig, out_dir / "actuator_drives.png"))
    plt.close(fig)
    return paths


def ev_tonal(res: dict) -> bool:
    """True when the result's PSD peaks sit at scenario tones (several per sensor)."""
    return sum(1 for p in res["psd_peaks"] if p["sensor"] == 1) > 1
