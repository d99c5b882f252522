"""The study pages of issue 8: robustness under plant mismatch and sim-to-real on the rig emulator.

A suite whose ``leaderboard.study`` is ``robustness`` or ``sim2real`` gets its page, JSON and figures
from here (``write_study``) instead of the generic tables of ``bench.leaderboard``.

Robustness (``leaderboard/robustness.md``), per controller, plant group (``fir`` or a tier) and
scenario, over the members (one cell each):

- *PSD-peak reduction* of a member: its worst PSD-peak reduction (the minimum over sensors and tones,
  %); *RMS reduction* of a member: the mean over the four sensors of the RMS reduction (%).
- *median* and *worst case* (minimum) of each over the members. An unbounded loop (``stable`` false)
  ranks below every bounded one: the worst case then reads "unbounded", and so does the median when
  half or more of the members are unbounded.
- *enhancement rate*: the fraction of members where control made the vibration worse, i.e. where
  the loop went unbounded, or any sensor's RMS reduction < -``ENHANCEMENT_TOL_PCT``, or the worst
  PSD-peak reduction < -``ENHANCEMENT_TOL_PCT``. The tolerance (0.1 percentage point) is there
  because ``none`` scores +-2e-14 % (the open-loop and the closed-loop runs round differently); it
  hides no real amplification (the paper's failure is tens to hundreds of %).
- *perturbation size* of a member (the figure's x-axis): the relative error of its secondary paths
  (actuators x1..x4 -> sensors d1..d4, what the controllers' models hold) against the nominal
  ``fir`` over 50-60 Hz, ``||H_member - H_fir||_F / ||H_fir||_F`` with H (16 paths x frequencies)
  the taps' frequency responses on a 0.1 Hz grid (``secondary_path_error``).

Sim-to-real (``leaderboard/sim2real.md``): the paper's tables (quoted) beside ours (measured; every
``rig`` number an emulated experiment), by design model: a row's design model is its ``model``
(``fxlms@ode``: FxLMS designed on ``ode``), else the suite's evaluation model (``fir``); a ``train``
row's is its training plant. Parts: (a) designed on ``fir`` under sim1/exp2/exp3; (b) on ``ode`` under
``tones:55``; (c) on ``ode-corrected`` under ``tones:55`` and sim1, with the fraction of the
``fir``-designed reduction it recovers; (d) the sim-vs-experiment NMSE of the signals.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from bench.leaderboard import (_f, _plt, _save, cell_numbers, commit_id, generated_line, plant_group, psd_figure,
                               unavailable_failed_lines)
from plants.fileio import atomic_write_json, atomic_write_text
from plants.machine import machine_info

ENHANCEMENT_TOL_PCT = 0.1
BAND_HZ = (50.0, 60.0)
EMULATED = "emulated experiment"
# the paper's Section 5 (quoted, not measured): the policy trained on the 3-DOF model, on the rig, 55 Hz sine
PAPER_ODE_55HZ = {"rms_reduction_pct": [-192.0, -54.0, -125.0, -69.0],
                  "peak_55hz_reduction_pct": [-797.0, -140.0, -500.0, -192.0]}


# ---------------------------------------------------------------- per-member numbers

def secondary_path_error(plant: str, band_hz=BAND_HZ, step_hz: float = 0.1) -> float:
    """Relative Frobenius error of ``plant``'s secondary paths (x1..x4 -> d1..d4) against the nominal
    ``fir`` over ``band_hz``: ``||H - H0||_F / ||H0||_F`` (a fraction; 0 for ``fir`` itself). Only FIR
    plants (``fir``, ``perturbed:TIER:SEED``)."""
    from scipy.signal import freqz

    from plants.registry import make_plant

    w0 = make_plant("fir").weights[:, 1:, :]
    w = make_plant(plant).weights[:, 1:, :]
    freqs = np.arange(band_hz[0], band_hz[1] + step_hz / 2, step_hz)
    fs = 1000.0

    def resp(taps):
        return np.stack([freqz(taps[o, i], worN=freqs, fs=fs)[1] for o in range(taps.shape[0])
                         for i in range(taps.shape[1])])

    h0, h = resp(w0), resp(w)
    return float(np.linalg.norm(h - h0) / np.linalg.norm(h0))


def member_numbers(result: dict) -> dict:
    """Headline numbers of one member (``cell_numbers``) plus ``enhanced`` (see the module text)."""
    n = cell_numbers(result)
    rms = [v for v in n["rms_reduction_pct"] if v is not None]
    worse = (not n["stable"]) or any(v < -ENHANCEMENT_TOL_PCT for v in rms) or (
        n["worst_peak_pct"] is not None and n["worst_peak_pct"] < -ENHANCEMENT_TOL_PCT)
    n["enhanced"] = bool(worse)
    # its own divergence guard fired (single cells only: a batched run's controller_info is the batch's)
    n["diverged"] = bool((result.get("controller_info") or {}).get("diverged"))
    return n


def _rank_stats(values: list, stable: list) -> dict:
    """Median and minimum, an unbounded member counting as -inf; None where unbounded decides it."""
    v = np.array([x if s and x is not None else -np.inf for x, s in zip(values, stable)], float)
    if v.size == 0:
        return {"median": None, "worst": None}
    med, worst = float(np.median(v)), float(np.min(v))
    return {"median": med if np.isfinite(med) else None, "worst": worst if np.isfinite(worst) else None}


def summarise(members: list) -> dict:
    """Median / worst case / enhancement rate over ``member_numbers`` dicts of one row."""
    stable = [m["stable"] for m in members]
    peak = _rank_stats([m["worst_peak_pct"] for m in members], stable)
    rms = _rank_stats([m["mean_rms_pct"] for m in members], stable)
    return {"n": len(members), "unbounded": int(sum(not s for s in stable)),
            "median_peak_pct": peak["median"], "worst_peak_pct": peak["worst"],
            "median_rms_pct": rms["median"], "worst_rms_pct": rms["worst"],
            "enhanced": int(sum(m["enhanced"] for m in members)),
            "enhancement_rate": float(np.mean([m["enhanced"] for m in members])) if members else None}


# ---------------------------------------------------------------- robustness

def robustness_doc(records: list, suite, command: str, commit: str) -> dict:
    """``robustness.json``: per controller / plant group / scenario the summary and its members."""
    ok = [r for r in records if r["status"] == "ok"]
    errors: dict = {}
    rows: dict = {}
    for r in ok:
        c = r["cell"]
        plant = c["plant"]
        if plant not in errors:
            errors[plant] = secondary_path_error(plant) if plant == "fir" or plant.startswith("perturbed:") else None
        m = member_numbers(r["result"])
        m.update(plant=plant, seed=c["seed"], path_error=errors[plant], train_seed=c.get("train_seed"))
        rows.setdefault(c["controller"]["label"], {}).setdefault(plant_group(plant), {}).setdefault(
            c["scenario"], []).append(m)
    table = {lab: {g: {s: dict(summarise(ms), members=ms) for s, ms in by_s.items()} for g, by_s in by_g.items()}
             for lab, by_g in rows.items()}
    pooled = {lab: {g: summarise([m for ms in by_s.values() for m in ms]) for g, by_s in by_g.items()}
              for lab, by_g in rows.items()}
    batch_walls = [r["batch_wall_s"] for r in records if "batch_wall_s" in r and r["cell"].get("batch")
                   and int(r["cell"]["plant"].rsplit(":", 1)[1]) == r["cell"]["batch"]["first"]]
    evals = sorted({(c.evaluation.seconds, c.evaluation.warmup, c.evaluation.model) for c in suite.cells})
    return {
        "suite": suite.name, "command": command, "commit": commit, "machine": machine_info(), "study": "robustness",
        "evaluation": [{"seconds": s, "warmup": w, "model": m} for s, w, m in evals],
        "definitions": {"enhancement_tol_pct": ENHANCEMENT_TOL_PCT, "path_error_band_hz": list(BAND_HZ),
                        "peak": "worst PSD-peak reduction of a member (min over sensors and tones), %",
                        "rms": "mean over the 4 sensors of the RMS reduction, %",
                        "enhanced": "unbounded, or any sensor's RMS reduction or the worst PSD-peak reduction "
                                    f"below -{ENHANCEMENT_TOL_PCT} %"},
        "results": table, "pooled": pooled,
        "cell_wall_s": float(sum(r.get("wall_s", 0.0) for r in records)),
        "batched_runs": len(batch_walls), "batched_run_wall_s": float(sum(batch_walls)),
        "unavailable": dict(suite.unavailable),
        "failed": [{"controller": r["cell"]["controller"]["label"], "plant": r["cell"]["plant"],
                    "scenario": r["cell"]["scenario"], "seed": r["cell"]["seed"], "error": r.get("error", "")}
                   for r in records if r["status"] == "failed"],
    }


def _cell(v, unbounded: int, spec=".1f") -> str:
    return "unbounded" if v is None and unbounded else _f(v, spec)


def render_robustness(doc: dict, suite, figure: str | None, wall_s: float | None) -> str:
    labels = [s.label for s in suite.controllers]
    groups = list(dict.fromkeys(plant_group(p) for p in suite.plants))
    scens = list(suite.scenarios)
    ev = "; ".join(f"{e['seconds']:g} s scored after {e['warmup']:g} s warm-up, designed on `{e['model']}`"
                   for e in doc["evaluation"])
    lines = [f"# {suite.leaderboard.title}", "",
             generated_line(doc), "",
             f"Evaluation: {ev} (the paper scores 30 s). All results are simulations on FIR plants.", ""]
    if suite.description:
        lines += [suite.description.strip(), ""]
    lines += [
        "**Definitions.** Per member (one perturbed plant): *peak* = its worst PSD-peak reduction (minimum over "
        "sensors and tones; Welch, ±0.5 Hz around each tone; `noise`: the 50–60 Hz band maximum), *RMS* = its "
        "mean RMS reduction over the four sensors, both `100 * (1 - controlled / uncontrolled)` %. *median* and "
        "*worst* are over the members; an unbounded loop ranks below everything (worst = unbounded; median = "
        "unbounded when at least half are). *enhancement rate*: the fraction of members where control made the "
        f"vibration worse — the loop went unbounded, or any sensor's RMS reduction or the worst PSD-peak "
        f"reduction is below -{ENHANCEMENT_TOL_PCT:g} % (the tolerance absorbs the ±2e-14 % rounding that "
        "`none` scores). Members are `perturbed:TIER:K` for the fixed K listed under each tier, member K scored "
        "with exciter seed K; batched members ran as one closed loop per controller and scenario. *worst RMS*: the "
        "lowest member's mean RMS reduction.", ""]
    if wall_s is not None:
        lines += [f"Wall time of the run that wrote this page: {wall_s:.0f} s on this machine "
                  f"({doc['ran']} cells run, {doc['cached']} cached; "
                  f"{doc['batched_runs']} batched runs, {doc['batched_run_wall_s']:.0f} s of worker time in "
                  f"them; all cells {doc['cell_wall_s']:.0f} s of worker time).", ""]
    # summary: enhancement rate pooled over scenarios
    head = ["controller"] + [f"`{g}`" for g in groups]
    lines += ["## Enhancement rate (all scenarios pooled)", "",
              "| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * len(groups)) + "|"]
    for lab in labels:
        if lab not in doc["pooled"]:
            continue
        cells = []
        for g in groups:
            s = doc["pooled"][lab].get(g)
            cells.append("n/a" if s is None else f"{100 * s['enhancement_rate']:.0f} % ({s['enhanced']}/{s['n']}"
                         + (f", {s['unbounded']} unbounded" if s["unbounded"] else "") + ")")
        lines.append(f"| `{lab}` | " + " | ".join(cells) + " |")
    lines.append("")
    cols = ["controller", "n", "median peak %", "worst peak %", "median RMS %", "worst RMS %", "enhancement rate",
            "unbounded"]
    for g in groups:
        members = sorted(int(p.rsplit(":", 1)[1]) for p in suite.plants if plant_group(p) == g and p != g)
        lines += [f"## `{g}`" + (f" (members {_ranges(members)})" if members else ""), ""]
        for scen in scens:
            rows = [(lab, doc["results"][lab][g][scen]) for lab in labels
                    if scen in doc["results"].get(lab, {}).get(g, {})]
            if not rows:
                continue
            lines += [f"### `{g}` / `{scen}`", "", "| " + " | ".join(cols) + " |",
                      "|" + "|".join(["---"] + ["---:"] * (len(cols) - 1)) + "|"]
            for lab, s in rows:
                u = s["unbounded"]
                lines.append(f"| `{lab}` | {s['n']} | {_cell(s['median_peak_pct'], u)} | {_cell(s['worst_peak_pct'], u)} | "
                             f"{_cell(s['median_rms_pct'], u)} | {_cell(s['worst_rms_pct'], u)} | "
                             f"{100 * s['enhancement_rate']:.0f} % | {u} |")
            lines.append("")
    if figure:
        lines += ["## Reduction against perturbation size", "",
                  "x: the member's relative secondary-path error against the nominal `fir` over 50–60 Hz, "
                  "`||H_member - H_fir||_F / ||H_fir||_F` (16 actuator-to-sensor paths, 0.1 Hz grid); one point "
                  "per member; y below -100 % drawn at -100 %; unbounded loops as crosses at the bottom.", "",
                  f"![reduction against perturbation size]({figure})", ""]
    lines += unavailable_failed_lines(doc)
    return "\n".join(lines)


def _ranges(ks: list) -> str:
    """[0, 1, 2, 5] -> "0..2, 5"."""
    out, start = [], None
    for i, k in enumerate(ks):
        if start is None:
            start = k
        if i + 1 == len(ks) or ks[i + 1] != k + 1:
            out.append(f"{start}..{k}" if k != start else f"{k}")
            start = None
    return ", ".join(out)




def robustness_figure(doc: dict, suite, path: Path) -> bool:
    """Scatter per member: reduction (peak, RMS) against its secondary-path error, per scenario."""
    plt = _plt()
    labels = [s.label for s in suite.controllers if s.label in doc["results"] and s.label != "none"]
    scens = list(suite.scenarios)
    if not labels:
        return False
    floor = -100.0
    fig, axes = plt.subplots(2, len(scens), figsize=(4.2 * len(scens), 7), sharex=True, sharey="row", squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, scen in enumerate(scens):
        for i, (key, ylabel) in enumerate((("worst_peak_pct", "worst PSD-peak reduction (%)"),
                                           ("mean_rms_pct", "mean RMS reduction (%)"))):
            ax = axes[i, j]
            for k, lab in enumerate(labels):
                ms = [m for g in doc["results"][lab].values() for m in g.get(scen, {}).get("members", [])
                      if m["path_error"] is not None]
                ok = [m for m in ms if m["stable"] and m[key] is not None]
                bad = [m for m in ms if not m["stable"]]
                col = colours[k % len(colours)]
                ax.scatter([m["path_error"] for m in ok], [max(m[key], floor) for m in ok], s=9, color=col,
                           label=lab if (i, j) == (0, 0) else None, alpha=0.7)
                if bad:
                    ax.scatter([m["path_error"] for m in bad], [floor] * len(bad), marker="x", s=20, color=col)
            ax.axhline(0, color="k", lw=0.8)
            ax.set_ylim(floor - 5, 105)
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(scen)
            if j == 0:
                ax.set_ylabel(ylabel)
            if i == 1:
                ax.set_xlabel("relative secondary-path error, 50-60 Hz")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{suite.name}: reduction against perturbation size (designed on nominal fir)")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return True


# ---------------------------------------------------------------- sim-to-real

def design_model(cell: dict) -> str:
    """The model a cell's controller was designed (or trained) on."""
    ctl = cell["controller"]
    if ctl.get("train"):
        return ctl["train"]["plant"]
    return ctl.get("model") or cell["evaluation"]["model"]


def base_name(cell: dict) -> str:
    """The row's controller without its design model: ``lqg@ode`` -> ``lqg``, ``lqg-sc@ode`` -> ``lqg-sc``
    (a named variant stays apart from its registry controller), ``ddpg@fir`` (trained) -> ``ddpg``."""
    label, model = cell["controller"]["label"], design_model(cell)
    return label[: -len(model) - 1] if label.endswith(f"@{model}") else label


def sim2real_doc(records: list, suite, command: str, commit: str) -> dict:
    """``sim2real.json``: measured rows per scenario and design model, the NMSE rows, the quoted rows."""
    from bench.sim2real import PAPER_NMSE_PCT
    from bench.tables import paper_reference_rows

    rows: dict = {}
    nmse: list = []
    for r in records:
        if r["status"] != "ok":
            continue
        c = r["cell"]
        n = member_numbers(r["result"])
        peaks = {(p["sensor"], p["freq_hz"]): p["reduction_pct"] for p in r["result"]["psd_peaks"]}
        entry = {"label": c["controller"]["label"], "controller": base_name(c), "design_model": design_model(c),
                 "plant": c["plant"], "scenario": c["scenario"], "seed": c["seed"], "train_seed": c.get("train_seed"),
                 "kind": r["result"].get("kind"), **n,
                 "peaks": [{"sensor": s, "freq_hz": f, "reduction_pct": v} for (s, f), v in sorted(peaks.items())]}
        if c.get("sim_vs_experiment"):
            sv = r["sim_vs_experiment"]
            nmse.append({"label": entry["label"], "controller": entry["controller"], "design_model": entry["design_model"],
                         "sim_plant": sv["sim_plant"], "scenario": c["scenario"], "seed": c["seed"],
                         "sensor_nmse_pct": [None if v is None else 100 * v for v in sv["sensor_nmse"]],
                         "actuator_nmse_pct": [None if v is None else 100 * v for v in sv["actuator_nmse"]],
                         "simulation_worst_peak_pct": cell_numbers(sv["simulation"])["worst_peak_pct"],
                         "experiment_worst_peak_pct": n["worst_peak_pct"]})
            continue
        rows.setdefault(c["scenario"], []).append(entry)
    # (c): how much of the fir-designed reduction the ode-corrected design recovers, per controller / scenario
    recovery = []
    for scen, entries in rows.items():
        by = {(e["controller"], e["design_model"]): e for e in entries if e["train_seed"] is None}
        for (name, model), e in by.items():
            if model != "ode-corrected" or (name, "fir") not in by:
                continue
            ref, odem = by[(name, "fir")], by.get((name, "ode"))
            recovery.append({"controller": name, "scenario": scen,
                             "fir_worst_peak_pct": ref["worst_peak_pct"] if ref["stable"] else None,
                             "ode_worst_peak_pct": (odem["worst_peak_pct"] if odem["stable"] else None) if odem else None,
                             "ode_corrected_worst_peak_pct": e["worst_peak_pct"] if e["stable"] else None,
                             "fir_mean_rms_pct": ref["mean_rms_pct"] if ref["stable"] else None,
                             "ode_mean_rms_pct": (odem["mean_rms_pct"] if odem["stable"] else None) if odem else None,
                             "ode_corrected_mean_rms_pct": e["mean_rms_pct"] if e["stable"] else None,
                             "recovered_fraction_peak": _ratio(e, ref, "worst_peak_pct"),
                             "recovered_fraction_rms": _ratio(e, ref, "mean_rms_pct")})
    not_run = [{"label": s.label, "agent": s.train.agent, "trained_on": s.train.plant, "steps": s.train.steps,
                "seeds": list(s.train_seeds)} for s in suite.controllers if s.train and s.label in suite.unavailable]
    evals = sorted({(c.evaluation.seconds, c.evaluation.warmup, c.evaluation.model) for c in suite.cells})
    return {"suite": suite.name, "command": command, "commit": commit, "machine": machine_info(), "study": "sim2real",
            "evaluation": [{"seconds": s, "warmup": w, "model": m} for s, w, m in evals],
            "rows": rows, "recovery": recovery, "nmse": nmse,
            "paper": {"quoted_not_measured": True, "fir_trained_ddpg": paper_reference_rows(),
                      "ode_trained_ddpg_rig_55hz": PAPER_ODE_55HZ, "sim_vs_experiment_nmse_pct": PAPER_NMSE_PCT},
            "unavailable": dict(suite.unavailable), "training_not_run": not_run,
            "failed": [{"controller": r["cell"]["controller"]["label"], "plant": r["cell"]["plant"],
                        "scenario": r["cell"]["scenario"], "seed": r["cell"]["seed"], "error": r.get("error", "")}
                       for r in records if r["status"] == "failed"]}


def _ratio(e: dict, ref: dict, key: str):
    """e's reduction over ref's; None unless both loops are bounded and ref's reduction is > 0."""
    if not (e["stable"] and ref["stable"]) or e[key] is None or ref[key] is None or ref[key] <= 0:
        return None
    return float(e[key] / ref[key])


def _label(e: dict) -> str:
    return f"`{e['label']}`" + (" (diverged: its guard switched the drives off)" if e.get("diverged") else "")


def _rms_row(label: str, marker: str, rms, worst, extra=()) -> str:
    return "| " + " | ".join([label, marker] + [_f(v) for v in rms] + [_f(worst)] + list(extra)) + " |"


def render_sim2real(doc: dict, suite, figures: dict) -> str:
    from bench.sim2real import PAPER_NMSE_PCT

    paper = doc["paper"]["fir_trained_ddpg"]
    ev = "; ".join(f"{e['seconds']:g} s scored after {e['warmup']:g} s warm-up" for e in doc["evaluation"])
    lines = [f"# {suite.leaderboard.title}", "",
             generated_line(doc), "",
             f"Every `rig` number here is an **{EMULATED}** (the rig emulator stands in for the hardware); "
             "rows marked *quoted* are the paper's (Feng et al.; `bench.tables.paper_reference_rows()`), not measured. "
             f"Evaluation: {ev}, exciter seed 0. Reductions `100 * (1 - controlled / uncontrolled)` %; *worst peak*: "
             "the minimum PSD-peak reduction over sensors and tones (Welch, ±0.5 Hz around each tone).", ""]
    if suite.description:
        lines += [suite.description.strip(), ""]
    head = "| controller | source | d1 RMS % | d2 RMS % | d3 RMS % | d4 RMS % | worst peak % |"
    sep = "|---|---|---:|---:|---:|---:|---:|"

    def measured(entries, model, label_fn=lambda e: _label(e)):
        out = []
        for e in entries:
            if e["design_model"] != model:
                continue
            if not e["stable"]:
                out.append(f"| {label_fn(e)} | measured ({EMULATED}) | unbounded | | | | |")
            else:
                out.append(_rms_row(label_fn(e), f"measured ({EMULATED})", e["rms_reduction_pct"], e["worst_peak_pct"]))
        return out

    lines += ["## (a) Designed / trained on `fir`, run on `rig` (the paper's Experiments #1–#3)", ""]
    for scen, key, name in (("sim1", "exp1", "Experiment #1 (52/55/58 Hz)"), ("exp2", "exp2", "Experiment #2 (53/56/59 Hz)"),
                            ("exp3", "exp3", "Experiment #3 (53/56/59 Hz, other amplitudes)")):
        entries = doc["rows"].get(scen, [])
        if not entries:
            continue
        ref = paper[key]
        lines += [f"### `rig` / `{scen}` — {name}, {EMULATED}", "", head, sep,
                  _rms_row("DDPG (paper)", "quoted", ref["rms_reduction_pct"], ref["worst_peak_pct"])]
        lines += measured(entries, "fir") + [""]
    tone = "tones:55"
    if tone in doc["rows"]:
        entries = doc["rows"][tone]
        q = PAPER_ODE_55HZ
        head55 = ("| controller | design model | source | d1 RMS % | d2 RMS % | d3 RMS % | d4 RMS % | "
                  "55 Hz peak d1 % | d2 % | d3 % | d4 % |")
        sep55 = "|---|---|---|" + "---:|" * 8
        lines += ["## (b), (c) Designed on `ode` / `ode-corrected`, run on `rig` under a 55 Hz sine", "",
                  "The paper's policy trained on its 3-DOF model amplified the vibration on the rig. Here the "
                  "classical model-based controllers are designed on the same kind of model (`ode`: our 3-DOF "
                  "model; `ode-corrected`: after the residual loop added the in-band 54.2 Hz mode, the 2 ms "
                  "drive lag and an effective 44 Hz mode) and run on the rig; `fir`-designed rows for comparison.", "",
                  f"### `rig` / `{tone}` — {EMULATED}", "", head55, sep55,
                  "| DDPG (paper) | 3-DOF model | quoted | " + " | ".join(_f(v) for v in q["rms_reduction_pct"]) + " | "
                  + " | ".join(_f(v) for v in q["peak_55hz_reduction_pct"]) + " |"]
        for model in ("ode", "ode-corrected", "fir"):
            for e in entries:
                if e["design_model"] != model:
                    continue
                pk = {p["sensor"]: p["reduction_pct"] for p in e["peaks"] if abs(p["freq_hz"] - 55) < 0.6}
                if not e["stable"]:
                    lines.append(f"| {_label(e)} | `{model}` | measured ({EMULATED}) | unbounded |" + " |" * 7)
                    continue
                lines.append(f"| {_label(e)} | `{model}` | measured ({EMULATED}) | "
                             + " | ".join(_f(v) for v in e["rms_reduction_pct"]) + " | "
                             + " | ".join(_f(pk.get(s)) for s in (1, 2, 3, 4)) + " |")
        lines.append("")
    if "sim1" in doc["rows"] and any(e["design_model"] != "fir" for e in doc["rows"]["sim1"]):
        lines += [f"### `rig` / `sim1` by design model — {EMULATED}", "",
                  "| controller | design model | d1 RMS % | d2 RMS % | d3 RMS % | d4 RMS % | worst peak % |",
                  "|---|---|---:|---:|---:|---:|---:|"]
        for model in ("ode", "ode-corrected", "fir"):
            for e in doc["rows"]["sim1"]:
                if e["design_model"] == model and (model != "fir" or any(
                        x["controller"] == e["controller"] and x["design_model"] != "fir" for x in doc["rows"]["sim1"])):
                    vals = ["unbounded"] + [""] * 4 if not e["stable"] else \
                        [_f(v) for v in e["rms_reduction_pct"]] + [_f(e["worst_peak_pct"])]
                    lines.append(f"| {_label(e)} | `{model}` | " + " | ".join(vals) + " |")
        lines.append("")
    if doc["recovery"]:
        lines += ["### (c) Does adding what the model lacked remove the failure?", "",
                  "Worst PSD-peak and mean RMS reduction (%) of the same controller designed on each model, on `rig`; "
                  "*recovered*: the `ode-corrected` design's reduction as a fraction of the `fir` design's (n/a where the "
                  "`fir` design does not reduce). A controller whose divergence guard fired drives nothing and scores 0.", "",
                  "| controller | scenario | peak: `fir` | `ode` | `ode-corrected` | recovered | RMS: `fir` | `ode` | "
                  "`ode-corrected` | recovered |", "|---|---|" + "---:|" * 8]
        for rc in doc["recovery"]:
            lines.append(f"| `{rc['controller']}` | `{rc['scenario']}` | {_f(rc['fir_worst_peak_pct'])} | "
                         f"{_f(rc['ode_worst_peak_pct'])} | {_f(rc['ode_corrected_worst_peak_pct'])} | "
                         f"{_f(rc['recovered_fraction_peak'], '.2f')} | {_f(rc['fir_mean_rms_pct'])} | "
                         f"{_f(rc['ode_mean_rms_pct'])} | {_f(rc['ode_corrected_mean_rms_pct'])} | "
                         f"{_f(rc['recovered_fraction_rms'], '.2f')} |")
        lines.append("")
    if doc["nmse"]:
        lines += ["## (d) Simulation (`fir`) vs emulated experiment (`rig`): NMSE of the signals", "",
                  "The same controller (designed on `fir`) and the same exciter drive, once on `fir` and once on `rig`; "
                  "NMSE `||y_rig - y_fir||² / ||y_rig - mean||²` over the scored window, %.", "",
                  "| controller | source | sensors d1 | d2 | d3 | d4 | actuators x1 | x2 | x3 | x4 | worst peak sim % | worst peak rig % |",
                  "|---|---|" + "---:|" * 10,
                  "| DDPG (paper, Exp #1) | quoted | " + " | ".join(f"{v:g}" for v in PAPER_NMSE_PCT["sensors"]) + " | "
                  + " | ".join(f"{v:g}" for v in PAPER_NMSE_PCT["actuators"]) + " | 62.2 | 47.5 |"]
        for n in doc["nmse"]:
            lines.append(f"| `{n['label']}` | measured ({EMULATED}) | " + " | ".join(_f(v) for v in n["sensor_nmse_pct"])
                         + " | " + " | ".join(_f(v) for v in n["actuator_nmse_pct"]) + f" | "
                         f"{_f(n['simulation_worst_peak_pct'])} | {_f(n['experiment_worst_peak_pct'])} |")
        lines.append("")
    for (plant, scen), (path, leader) in figures.items():
        lines += [f"## PSD before/after: `{leader}` on `{plant}` / `{scen}` ({EMULATED})", "",
                  f"![PSD of {leader} on {plant}/{scen}]({path})", ""]
    trained = any(e["train_seed"] is not None for rows in doc["rows"].values() for e in rows)
    lines += ["## Learning agents", ""]
    if trained:
        on_models = any(e["train_seed"] is not None and e["design_model"] != "fir"
                        for rows in doc["rows"].values() for e in rows)
        lines += ["The `train` rows (`AGENT@PLANT`) are agents retrained on PLANT by this suite, one row per training "
                  "seed in seed order; the suite file gives each recipe." + ("" if on_models else
                  " Agents retrained on `ode` / `ode-corrected` are `train` controllers of the suite `sim2real-rl` "
                  "(`leaderboard/sim2real-rl.md`)."), ""]
    else:
        lines += ["The shipped policies (trained on `fir`) enter as rows where their files exist; missing ones are "
                  "listed below as not available. Agents retrained on `ode` / `ode-corrected` are `train` controllers "
                  "of the suite `sim2real-rl` (`avcbench bench sim2real-rl`; about 35 min on two cores, or "
                  "`--backend ray`).", ""]
    if doc["training_not_run"]:
        lines += [f"- `{t['label']}`: {t['agent']} trained on `{t['trained_on']}`, {t['steps']} steps, seeds "
                  f"{t['seeds']}: not run ({doc['unavailable'].get(t['label'], '')})" for t in doc["training_not_run"]]
        lines.append("")
    lines += unavailable_failed_lines(doc)
    return "\n".join(lines)


# ---------------------------------------------------------------- writing

def write_study(run, lb_dir: str | Path, command: str, commit: str | None = None) -> list:
    """Write a study suite's page, JSON and figures under ``lb_dir``; returns the paths (page first)."""
    from bench.leaderboard import leading_controller  # noqa: F401 - same selection rule as the tables
    from bench.runner import psd_file
    from plants.scenarios import make_scenario

    suite = run.suite
    lb_dir = Path(lb_dir)
    commit = commit or commit_id()
    fig_dir = lb_dir / suite.leaderboard.figures
    written = []
    if suite.leaderboard.study == "robustness":
        doc = robustness_doc(run.records, suite, command, commit)
        name = f"{suite.name}-reduction-vs-path-error.png"
        fig = f"{suite.leaderboard.figures}/{name}" if robustness_figure(doc, suite, fig_dir / name) else None
        if fig:
            written.append(fig_dir / name)
        doc.update(wall_s=round(run.seconds_wall, 1), ran=run.ran, cached=run.cached)
        text = render_robustness(doc, suite, fig, run.seconds_wall if run.ran else None)
    elif suite.leaderboard.study == "sim2real":
        doc = sim2real_doc(run.records, suite, command, commit)
        figures = {}
        for plant, scen in suite.leaderboard.psd:
            entries = [e for e in doc["rows"].get(scen, []) if e["plant"] == plant and e["stable"]
                       and e["controller"] not in ("none", "bound") and e["worst_peak_pct"] is not None]
            if not entries:
                continue
            best = max(entries, key=lambda e: e["mean_peak_pct"])
            rec = next((r for r in run.records if r["status"] == "ok" and r["cell"]["controller"]["label"] == best["label"]
                        and r["cell"]["plant"] == plant and r["cell"]["scenario"] == scen
                        and not r["cell"].get("sim_vs_experiment")), None)
            pf = psd_file(run.out_dir, rec) if rec else None
            if pf is None or not pf.is_file():
                continue
            with np.load(pf) as z:
                psd = {k: z[k] for k in z.files}
            sc = make_scenario(scen)
            name = f"{suite.name}-psd-{re.sub('[^A-Za-z0-9_.-]+', '-', plant)}-{re.sub('[^A-Za-z0-9_.-]+', '-', scen)}.png"
            psd_figure(psd, best["label"], plant, scen, fig_dir / name, sc.tones_hz if sc.tonal else ())
            figures[(plant, scen)] = (f"{suite.leaderboard.figures}/{name}", best["label"])
            written.append(fig_dir / name)
        doc["wall_s"] = round(run.seconds_wall, 1)
        text = render_sim2real(doc, suite, figures)
    else:
        raise ValueError(f"unknown study {suite.leaderboard.study!r}")
    atomic_write_json(lb_dir / suite.leaderboard.results, doc)
    atomic_write_text(lb_dir / suite.leaderboard.page, text)
    return [lb_dir / suite.leaderboard.page, lb_dir / suite.leaderboard.results] + written
