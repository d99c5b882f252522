"""avcbench demo: the main job on the embedded default, in a few minutes on 2 cores."""
from __future__ import annotations

import click

from bench.cliutil import info


def available_controllers() -> list[tuple[str, str | None]]:
    """(name, reason it is unavailable or None) for every controller name of the registry."""
    from agents.registry import BUILTIN, POLICIES, controller_names, policy_path

    out = []
    for name in controller_names():
        reason = None
        if name in BUILTIN:
            import importlib.util

            module = BUILTIN[name].split(":")[0]
            if importlib.util.find_spec(module) is None:
                reason = f"{module} not in this version"
        elif name in POLICIES and not policy_path(name).is_file():
            reason = "no shipped policy"
        out.append((name, reason))
    return out


@click.command(name="demo")
@click.option("--out", "out_dir", default="runs/demo", show_default=True, type=click.Path(file_okay=False))
@click.option("--seconds", default=30.0, show_default=True, type=float, help="Scored seconds per run (paper: 30).")
@click.option("--warmup", default=5.0, show_default=True, type=float)
@click.option("--plots/--no-plots", default=True, show_default=True, help="Write the paper's figures per run.")
def command(out_dir, seconds, warmup, plots):
    """Identify the FIR plant from the shipped rig records, evaluate every controller that exists on
    sim1 on `fir` (simulation) and on `rig` (emulated experiment), print the paper-style tables and
    write figures and a summary under runs/demo/."""
    import time

    import numpy as np

    from bench.evaluate import check_run_size, evaluate
    from bench.metrics import summary
    from bench.tables import format_result, paper_reference_rows
    from plants.errors import BadInput
    from plants.fileio import atomic_write_json, atomic_write_text, make_folder
    from plants.fir import SHIPPED_PLANT, load_plant_file, save_plant_file
    from plants.identify import identify_shipped

    check_run_size(seconds, warmup)   # refused here, not once per controller as "skipped"
    t_start = time.perf_counter()
    out = make_folder(out_dir, "--out")
    click.echo("== 1. Identification: 5-in/4-out FIR, 50 taps, ridge least squares, from the shipped rig records")
    ident = identify_shipped("ridge")
    save_plant_file(out / "fir_plant.npz", ident.weights, 1000.0, "ridge", "made by `avcbench demo`", ident.nmse)
    same = np.allclose(ident.weights, load_plant_file(SHIPPED_PLANT)["weights"], atol=1e-9)
    click.echo(f"   held-out NMSE per path: worst {100 * np.nanmax(ident.nmse):.2f} %, median "
               f"{100 * np.nanmedian(ident.nmse):.2f} % (paper's check: all below 20 %); "
               f"{'identical to' if same else 'DIFFERENT from'} the shipped plant `fir`")
    lines = ["# avcbench demo", "", f"Made by `avcbench demo --seconds {seconds:g} --warmup {warmup:g}`. "
             "Plant `fir`: simulation on the identified FIR model. Plant `rig`: **emulated experiment** on "
             "the rig emulator (a stand-in for hardware, not a measurement).", "",
             "| controller | plant | kind | RMS reduction per sensor (%) | worst PSD-peak red. (%) | mean PSD-peak red. (%) | actuator peak (V) | stable |",
             "|---|---|---|---|---|---|---|---|"]
    ref = paper_reference_rows()["sim1"]
    lines.append("| paper DDPG (*quoted, not measured*) | FIR (paper) | simulation | "
                 + ", ".join(f"{v:.1f}" for v in ref["rms_reduction_pct"]) + f" | {ref['worst_peak_pct']:.1f} | "
                 + f"{np.mean([v for vs in ref['peak_reduction_pct'].values() for v in vs]):.1f} | n/a | n/a |")
    results = []
    click.echo("== 2. Closed loop on sim1 (52 + 55 + 58 Hz)")
    for name, reason in available_controllers():
        if reason:
            click.echo(f"   {name}: skipped ({reason})")
            continue
        for plant in ("fir", "rig"):
            try:
                ev = evaluate(name, plant=plant, scenario="sim1", seconds=seconds, warmup=warmup, seed=0)
            except BadInput as exc:
                click.echo(f"   {name} on {plant}: skipped ({exc})")
                continue
            res = ev.results[0]
            results.append(res)
            click.echo(format_result(res))
            if plots:
                try:
                    from bench.plots import plot_evaluation

                    plot_evaluation(ev, out / f"{name}_{plant}")
                except ImportError:
                    pass
            s = summary(res)
            lines.append(f"| {name} | {plant} | {res['kind']} | "
                         + ", ".join("n/a" if v is None else f"{v:.1f}" for v in res["rms"]["reduction_pct"])
                         + f" | {s['worst_peak_pct']:.1f} | {s['mean_peak_pct']:.1f} | {res['actuator_max_abs_v']:.2f} | {res['stable']} |")
    atomic_write_json(out / "results.json", results)
    atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    click.echo("\n".join(lines))
    info(f"wrote {out}/summary.md, {out}/results.json ({time.perf_counter() - t_start:.0f} s)")
