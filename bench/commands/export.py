"""``avcbench export CONTROLLER --out DIR``: C99 kernel sources, test bench, benchmark and Makefile."""
from __future__ import annotations

from pathlib import Path

import click

from bench.cliutil import emit_json, info
from plants.errors import BadInput

DEFAULT_RESULTS = Path("leaderboard") / "results.json"


@click.command(name="export")
@click.argument("controller", required=False)
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder to write the sources into (created if missing).")
@click.option("--top", is_flag=True, help="Export the leaderboard's leading exportable controller instead.")
@click.option("--results", "results_path", default=str(DEFAULT_RESULTS), show_default=True,
              type=click.Path(dir_okay=False, path_type=Path), help="Leaderboard results read by --top.")
@click.option("--prefix", default="avc", show_default=True, help="C identifier prefix of every exported symbol.")
@click.option("--steps", default=10_000, show_default=True, type=int, help="Closed-loop test-vector steps.")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the test plant and exciter.")
@click.option("--weights", type=click.Choice(["f32", "auto", "f16"]), default="f32", show_default=True,
              help="MLP weight storage: f32; auto = binary16 iff every weight is exactly representable; "
                   "f16 (refused if not exact).")
@click.option("--json", "as_json", is_flag=True, help="Print the manifest as one JSON document.")
def command(controller, out_dir, top, results_path, prefix, steps, seed, weights, as_json):
    """Export CONTROLLER (ddpg, td3, sac, ppo, ddpg-dr, td3-dr, reinforce, reinforce-bb, an actor file, or the linear fxlms,
    fxlms-fb, lqg: designed on fir, adapted 10 s on fir/sim1 and frozen) as a 1 kHz C99 kernel;
    then `make -C DIR test bench` checks it against PyTorch and times it."""
    import torch

    from deploy import export as dexport
    from deploy.export import export_controller, top_controller
    from plants.fileio import check_writable

    torch.set_num_threads(1)
    if top and controller:
        raise BadInput("give either CONTROLLER or --top, not both")
    if top:
        controller = top_controller(results_path)
        info(f"--top: {controller} leads {results_path} (worst-case PSD-peak reduction, rig, sim1)")
    if not controller:
        raise BadInput("missing CONTROLLER (or --top)")
    dexport.check_controller(controller)  # refuse an unknown name before any progress message
    dexport.check_options(prefix, steps, seed, weights)
    check_writable(out_dir, "--out", folder=True)  # before the recording, not after it
    info(f"recording {steps} closed-loop steps of {controller} and generating C sources ...")
    manifest = export_controller(controller, out_dir, prefix=prefix, steps=steps, seed=seed, weights=weights)
    if as_json:
        emit_json(manifest)
    else:
        info(f"wrote {len(manifest['files'])} files to {out_dir} (model hash {manifest['model_hash']}); "
             f"next: make -C {out_dir} test bench")
