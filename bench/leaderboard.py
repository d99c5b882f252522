"""The leaderboard: markdown tables, ``results.json`` and PNG figures from a suite's cell records.

One table per plant group x scenario (a plant group is a plant, or all members ``perturbed:TIER:*`` of
a tier), rows in the paper's layout: RMS reduction per sensor d1..d4, worst and mean PSD-peak
reduction, the fraction of the ``bound``'s reduction, the actuator peak, and n (cells averaged: seeds,
training seeds, tier members). All reductions are ``100 * (1 - controlled / uncontrolled)`` in %;
PSD peaks are on the Welch PSD (V^2/Hz) within +-0.5 Hz of each tone (noise-like scenarios: the 50-60
Hz band maximum). "of bound" is the row's mean RMS reduction divided by the ``bound``'s on the same
cells. The paper's own DDPG numbers appear as a reference row, quoted, not measured. ``rig`` tables
are emulated experiments.

``results.json`` holds every number: ``results[controller][plant][scenario]`` (one plant name each,
with its cells), ``groups[controller][plant_group][scenario]`` (the table rows), ``unavailable``,
``failed``, and the command and commit that produced it.
"""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np

from plants.fileio import atomic_path, atomic_write_json, atomic_write_text

ROOT = Path(__file__).resolve().parent.parent
PAPER_ROW = "DDPG (paper; quoted, not measured)"
CHART_FLOOR_PCT = -100.0   # bar charts draw worse reductions at this value, labelled with the number
# rig/scenario -> the paper's experiment; fir/sim1 -> Simulation #1 (bench.tables.paper_reference_rows)
PAPER_KEYS = {("fir", "sim1"): "sim1", ("rig", "sim1"): "exp1", ("rig", "exp2"): "exp2", ("rig", "exp3"): "exp3"}


def commit_id() -> str:
    """``git rev-parse --short HEAD`` of the repository, or "uncommitted"."""
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT,
                             timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "uncommitted"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "uncommitted"


def plant_group(plant: str) -> str:
    """``perturbed:TIER:SEED`` -> ``perturbed:TIER``; other plants are their own group."""
    m = re.fullmatch(r"perturbed:([a-z]+):\d+", plant)
    return f"perturbed:{m.group(1)}" if m else plant


# ---------------------------------------------------------------- numbers

def cell_numbers(result: dict) -> dict:
    """Headline numbers of one evaluation result (the contract's evaluate JSON); None where a
    number is undefined (e.g. a zero uncontrolled peak)."""
    peaks = [p["reduction_pct"] for p in result["psd_peaks"] if p.get("reduction_pct") is not None]
    rr = result["rms"]["reduction_pct"]
    rr_ok = [v for v in rr if v is not None]
    return {
        "rms_reduction_pct": list(rr),
        "worst_peak_pct": float(min(peaks)) if peaks else None,
        "mean_peak_pct": float(np.mean(peaks)) if peaks else None,
        "worst_rms_pct": float(min(rr_ok)) if rr_ok else None,
        "mean_rms_pct": float(np.mean(rr_ok)) if rr_ok else None,
        "actuator_max_abs_v": result["actuator_max_abs_v"],
        "stable": bool(result["stable"]),
    }


def _mean(values):
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def aggregate(cells: list) -> dict:
    """Mean over the *stable* cells of each number (``cells``: ``cell_numbers`` dicts + seed fields);
    an unbounded loop stops early and its numbers mean nothing, so it is counted in ``unstable``
    instead (all numbers None when no cell is stable)."""
    ok = [c for c in cells if c["stable"]]
    out = {"n": len(cells), "unstable": len(cells) - len(ok),
           "rms_reduction_pct": [_mean([c["rms_reduction_pct"][s] for c in ok]) for s in range(4)]}
    for k in ("worst_peak_pct", "mean_peak_pct", "worst_rms_pct", "mean_rms_pct", "actuator_max_abs_v"):
        out[k] = _mean([c[k] for c in ok])
    out["min_worst_peak_pct"] = min((c["worst_peak_pct"] for c in ok if c["worst_peak_pct"] is not None), default=None)
    return out


def build_results(records: list, suite, command: str, commit: str) -> dict:
    """The leaderboard's ``results.json`` document from a run's records (suite order kept)."""
    from bench.tables import paper_reference_rows

    ok = [r for r in records if r["status"] == "ok"]
    per_cell: dict = {}
    for r in ok:
        c = r["cell"]
        nums = cell_numbers(r["result"])
        nums.update({"seed": c["seed"], "train_seed": c.get("train_seed"), "kind": r["result"].get("kind"),
                     "psd_peaks": [{k: p[k] for k in ("sensor", "freq_hz", "reduction_pct")} for p in r["result"]["psd_peaks"]]})
        per_cell.setdefault(c["controller"]["label"], {}).setdefault(c["plant"], {}).setdefault(c["scenario"], []).append(nums)
    bound = per_cell.get("bound", {})

    def bound_fraction(label, plants, scenario):
        if label == "bound" or not bound:
            return 1.0 if label == "bound" and bound else None
        mine, ref = [], []
        for plant in plants:
            b = {x["seed"]: x for x in bound.get(plant, {}).get(scenario, []) if x["stable"]}
            for x in per_cell[label].get(plant, {}).get(scenario, []):
                if (x["stable"] and x["seed"] in b and x["mean_rms_pct"] is not None
                        and b[x["seed"]]["mean_rms_pct"] is not None):
                    mine.append(x["mean_rms_pct"])
                    ref.append(b[x["seed"]]["mean_rms_pct"])
        return float(np.mean(mine) / np.mean(ref)) if mine and np.mean(ref) != 0 else None

    results, groups = {}, {}
    for label, by_plant in per_cell.items():
        for plant, by_scen in by_plant.items():
            for scen, cells in by_scen.items():
                agg = aggregate(cells)
                agg["bound_fraction"] = bound_fraction(label, [plant], scen)
                agg["kind"] = cells[0]["kind"]
                agg["cells"] = cells
                results.setdefault(label, {}).setdefault(plant, {})[scen] = agg
        for group in dict.fromkeys(plant_group(p) for p in by_plant):
            members = [p for p in by_plant if plant_group(p) == group]
            for scen in dict.fromkeys(s for p in members for s in by_plant[p]):
                cells = [x for p in members for x in by_plant[p].get(scen, [])]
                agg = aggregate(cells)
                agg["bound_fraction"] = bound_fraction(label, members, scen)
                agg["kind"] = cells[0]["kind"]
                agg["plants"] = len(members)
                groups.setdefault(label, {}).setdefault(group, {})[scen] = agg
    evals = sorted({(c.evaluation.seconds, c.evaluation.warmup, c.evaluation.model) for c in suite.cells})
    return {
        "suite": suite.name,
        "command": command,
        "commit": commit,
        "evaluation": [{"seconds": s, "warmup": w, "model": m} for s, w, m in evals],
        "results": results,
        "groups": groups,
        "unavailable": {lab: reason for lab, reason in suite.unavailable.items()},
        "failed": [{"controller": r["cell"]["controller"]["label"], "plant": r["cell"]["plant"],
                    "scenario": r["cell"]["scenario"], "seed": r["cell"]["seed"], "error": r.get("error", "")}
                   for r in records if r["status"] == "failed"],
        "reference": {"controller": PAPER_ROW, "quoted_not_measured": True, "rows": _jsonable(paper_reference_rows())},
    }


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


# ---------------------------------------------------------------- markdown

def _f(v, spec=".1f"):
    if v is None:
        return "n/a"
    text = format(v, spec)
    return text[1:] if text.startswith("-") and float(text) == 0 else text   # no "-0.0"


def _paper_row(plant_grp: str, scenario: str) -> list | None:
    from bench.tables import paper_reference_rows

    key = PAPER_KEYS.get((plant_grp, scenario))
    if key is None:
        return None
    ref = paper_reference_rows()[key]
    peaks = ref.get("peak_reduction_pct")
    mean_peak = float(np.mean([v for vs in peaks.values() for v in vs])) if peaks else None
    rr = ref["rms_reduction_pct"]
    return [f"*{PAPER_ROW}*"] + [_f(v) for v in rr] + [_f(ref["worst_peak_pct"]), _f(mean_peak), "n/a", "n/a", "-"]


def _table(doc: dict, controllers: list, group: str, scenario: str) -> str:
    head = ["controller", "d1 RMS %", "d2 RMS %", "d3 RMS %", "d4 RMS %", "worst peak %", "mean peak %",
            "of bound", "actuator peak (V)", "n"]
    rows = []
    for label in controllers:
        agg = doc["groups"].get(label, {}).get(group, {}).get(scenario)
        if agg is None:
            continue
        name = f"`{label}`" + (f" (unbounded in {agg['unstable']} of {agg['n']})" if agg["unstable"] else "")
        if agg["unstable"] == agg["n"]:
            rows.append([name] + ["unbounded"] * 8 + [str(agg["n"])])
            continue
        rows.append([name] + [_f(v) for v in agg["rms_reduction_pct"]]
                    + [_f(agg["worst_peak_pct"]), _f(agg["mean_peak_pct"]), _f(agg["bound_fraction"], ".2f"),
                       _f(agg["actuator_max_abs_v"], ".3f"), str(agg["n"])])
    paper = _paper_row(group, scenario)
    if paper:
        rows.append(paper)
    out = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def _eval_text(doc: dict) -> str:
    parts = [f"{e['seconds']:g} s scored after {e['warmup']:g} s warm-up (design model `{e['model']}`)"
             for e in doc["evaluation"]]
    text = "; ".join(parts)
    if any(e["seconds"] < 30 for e in doc["evaluation"]):
        text += " — shorter than the paper's 30 s records, to keep the suite within CI's budget"
    return text


def render_markdown(doc: dict, suite, figures: dict) -> str:
    """The leaderboard page (markdown) of a suite."""
    controllers = [s.label for s in suite.controllers]
    groups = list(dict.fromkeys(plant_group(p) for p in suite.plants))
    lines = [f"# {suite.leaderboard.title}", "",
             f"Generated by `{doc['command']}` at commit `{doc['commit']}`. Do not edit: regenerate.", "",
             f"Evaluation: {_eval_text(doc)}.", "",
             "Reductions are `100 * (1 - controlled / uncontrolled)` in %, means over the n cells of a row "
             "(evaluation seeds, training seeds, tier members) whose loop stayed bounded; a row says in how many "
             "cells the loop went unbounded (numbers of an unbounded run mean nothing). *worst/mean peak*: over the PSD peaks at each "
             "sensor and tone (Welch, V²/Hz, ±0.5 Hz around each tone; noise-like scenarios: the 50–60 Hz band "
             "maximum). *of bound*: the row's mean RMS reduction over the `bound`'s (the optimal causal linear "
             "controller on the same plant). *actuator peak*: the largest |drive| (limit 2 V). "
             f"The row *{PAPER_ROW}* quotes the paper's DDPG (Simulation #1 on `fir`, Experiments #1–#3 on `rig`); "
             "it was not measured here.", ""]
    if suite.description:
        lines += [suite.description.strip(), ""]
    for group in groups:
        kind = "emulated experiment" if group == "rig" else "simulation"
        members = sorted({p for p in suite.plants if plant_group(p) == group})
        extra = f", {len(members)} members: {', '.join(m.rsplit(':', 1)[-1] for m in members)}" if group.startswith("perturbed:") else ""
        lines += [f"## `{group}` ({kind}{extra})", ""]
        for scen in suite.scenarios:
            if not any(scen in doc["groups"].get(c, {}).get(group, {}) for c in controllers) and not any(
                    c.scenario == scen and plant_group(c.plant) == group for c in suite.cells):
                continue
            lines += [f"### `{group}` / `{scen}`" + (" — emulated experiment" if group == "rig" else ""), "",
                      _table(doc, controllers, group, scen), ""]
        if group in figures:
            lines += [f"![reduction per controller on {group}]({figures[group]})", ""]
    for (plant, scen), (path, leader) in figures.get("psd", {}).items():
        lines += [f"## PSD before/after: `{leader}` on `{plant}` / `{scen}` (like the paper's Figure 10)", "",
                  f"![PSD of {leader} on {plant}/{scen}]({path})", ""]
    if doc["unavailable"]:
        lines += ["## Not measured (not available in this version)", ""]
        lines += [f"- `{lab}`: {reason}" for lab, reason in doc["unavailable"].items()] + [""]
    if doc["failed"]:
        lines += ["## Failed cells", ""]
        lines += [f"- `{f['controller']}` / `{f['plant']}` / `{f['scenario']}` / seed {f['seed']}: {f['error']}"
                  for f in doc["failed"]] + [""]
    return "\n".join(lines)


# ---------------------------------------------------------------- figures

def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png", metadata={"Software": None})


def bar_chart(doc: dict, suite, group: str, path: Path) -> bool:
    """Grouped bars: mean RMS and worst PSD-peak reduction per controller, one colour per scenario."""
    plt = _plt()
    controllers = [s.label for s in suite.controllers if s.label != "none" and group in doc["groups"].get(s.label, {})]
    scens = [s for s in suite.scenarios if any(s in doc["groups"][c][group] for c in controllers)]
    if not controllers or not scens:
        return False
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 0.9 * len(controllers) + 2), 6.5), sharex=True)
    x = np.arange(len(controllers))
    width = 0.8 / len(scens)
    for metric, ax, ylabel in (("mean_rms_pct", axes[0], "mean RMS reduction (%)"),
                               ("worst_peak_pct", axes[1], "worst PSD-peak reduction (%)")):
        for k, scen in enumerate(scens):
            vals = [doc["groups"][c][group].get(scen, {}).get(metric) for c in controllers]
            xs = x + (k - (len(scens) - 1) / 2) * width
            shown = [np.nan if v is None else max(v, CHART_FLOOR_PCT) for v in vals]
            ax.bar(xs, shown, width, label=scen)
            for xi, v, c in zip(xs, vals, controllers):   # label what the axis cannot show
                agg = doc["groups"][c][group].get(scen)
                if agg and agg["unstable"] == agg["n"]:
                    ax.text(xi, 0, "unbounded", rotation=90, ha="center", va="bottom", fontsize=6)
                elif v is not None and v < CHART_FLOOR_PCT:
                    ax.text(xi, CHART_FLOOR_PCT, f"{v:.0f}", rotation=90, ha="center", va="bottom", fontsize=6)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_ylabel(ylabel)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(ncol=len(scens), fontsize=8)
    axes[1].set_xticks(x, controllers, rotation=30, ha="right")
    kind = "emulated experiment" if group == "rig" else "simulation"
    axes[0].set_title(f"{suite.name}: reduction per controller on {group} ({kind})")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return True


def leading_controller(doc: dict, suite, plant: str, scenario: str) -> str | None:
    """The measured controller (not ``none``/``bound``) with the best mean PSD-peak reduction among
    stable rows on (plant, scenario)."""
    best, best_v = None, -np.inf
    for s in suite.controllers:
        if s.label in ("none", "bound"):
            continue
        agg = doc["results"].get(s.label, {}).get(plant, {}).get(scenario)
        if agg and not agg["unstable"] and agg["mean_peak_pct"] is not None and agg["mean_peak_pct"] > best_v:
            best, best_v = s.label, agg["mean_peak_pct"]
    return best


def psd_figure(psd: dict, label: str, plant: str, scenario: str, path: Path, tones_hz=()) -> None:
    """PSD before/after per sensor (the paper's Figure 10 layout)."""
    plt = _plt()
    f = psd["freqs_hz"]
    fig, axes = plt.subplots(2, 2, figsize=(9, 6), sharex=True)
    for s, ax in enumerate(axes.ravel()):
        ax.semilogy(f, psd["uncontrolled_v2_hz"][:, s], label="uncontrolled", lw=1.0)
        ax.semilogy(f, psd["controlled_v2_hz"][:, s], label=f"{label}", lw=1.0)
        for t in tones_hz:
            ax.axvline(t, color="0.6", lw=0.5, ls=":")
        ax.set_title(f"d{s + 1}", fontsize=9)
        ax.set_xlim(30, 80)
        ax.grid(alpha=0.3, which="both")
    for ax in axes[1]:
        ax.set_xlabel("frequency (Hz)")
    for ax in axes[:, 0]:
        ax.set_ylabel("PSD (V²/Hz)")
    axes[0, 0].legend(fontsize=8)
    kind = "emulated experiment" if plant == "rig" else "simulation"
    fig.suptitle(f"{label} on {plant} ({kind}), {scenario}: PSD before/after control")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


# ---------------------------------------------------------------- writing

def write_leaderboard(run, lb_dir: str | Path, command: str, commit: str | None = None) -> list:
    """Write the suite's page, results JSON and figures under ``lb_dir``; returns the paths. A suite with
    ``leaderboard.study`` gets its study page instead (``bench.studies.write_study``)."""
    from bench.runner import psd_file
    from plants.scenarios import make_scenario

    suite = run.suite
    if suite.leaderboard.study:           # a study suite (issue 8): its own page, bench.studies
        from bench.studies import write_study

        return write_study(run, lb_dir, command, commit)
    lb_dir = Path(lb_dir)
    commit = commit or commit_id()
    doc = build_results(run.records, suite, command, commit)
    fig_dir = lb_dir / suite.leaderboard.figures
    written, figures = [], {}
    for group in dict.fromkeys(plant_group(p) for p in suite.plants):
        name = f"{suite.name}-{re.sub('[^A-Za-z0-9_.-]+', '-', group)}-reduction.png"
        if bar_chart(doc, suite, group, fig_dir / name):
            figures[group] = f"{suite.leaderboard.figures}/{name}"
            written.append(fig_dir / name)
    figures["psd"] = {}
    for plant, scen in suite.leaderboard.psd:
        leader = leading_controller(doc, suite, plant, scen)
        if leader is None:
            continue
        rec = next((r for r in run.records if r["status"] == "ok" and r["cell"]["controller"]["label"] == leader
                    and r["cell"]["plant"] == plant and r["cell"]["scenario"] == scen), None)
        pf = psd_file(run.out_dir, rec) if rec else None
        if pf is None or not pf.is_file():
            continue
        with np.load(pf) as z:
            psd = {k: z[k] for k in z.files}
        sc = make_scenario(scen)
        name = f"{suite.name}-psd-{re.sub('[^A-Za-z0-9_.-]+', '-', plant)}-{re.sub('[^A-Za-z0-9_.-]+', '-', scen)}.png"
        psd_figure(psd, leader, plant, scen, fig_dir / name, sc.tones_hz if sc.tonal else ())
        figures["psd"][(plant, scen)] = (f"{suite.leaderboard.figures}/{name}", leader)
        written.append(fig_dir / name)
    atomic_write_json(lb_dir / suite.leaderboard.results, doc)
    atomic_write_text(lb_dir / suite.leaderboard.page, render_markdown(doc, suite, figures))
    return [lb_dir / suite.leaderboard.page, lb_dir / suite.leaderboard.results] + written
