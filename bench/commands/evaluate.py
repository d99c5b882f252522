"""avcbench evaluate CONTROLLER --plant P --scenario S [--seconds 30] [--warmup 5] [--seed 0] [--json]
[--plot DIR] [--rerun FILE]"""
from __future__ import annotations

import click

from bench.cliutil import emit_json, info


def parse_options(items) -> dict:
    """["mu=0.5", "normalised=true"] -> {"mu": 0.5, "normalised": True}; a malformed item is BadInput."""
    import json

    from plants.errors import BadInput

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise BadInput(f"--option {item!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


@click.command(name="evaluate")
@click.argument("controller")
@click.option("--plant", default="fir", show_default=True, help="fir, fir:PATH, fir-broadband, ode, ode-corrected, rig, perturbed:TIER[:SEED].")
@click.option("--scenario", default="sim1", show_default=True, help="sim1, exp2, exp3, noise, tones:..., band:LO-HI, chirp:LO-HI.")
@click.option("--seconds", default=30.0, show_default=True, type=float, help="Scored duration (s), after the warm-up.")
@click.option("--warmup", default=5.0, show_default=True, type=float, help="Discarded start (s).")
@click.option("--seed", default=0, show_default=True, type=int, help="Exciter (and sensor-noise) seed.")
@click.option("--batch", default=1, show_default=True, type=int, help="Evaluate seeds SEED..SEED+BATCH-1 at once.")
@click.option("--model", default="fir", show_default=True, help="Design model given to model-based controllers.")
@click.option("--option", "options", multiple=True, metavar="KEY=VALUE",
              help="Controller option (repeatable), e.g. --option mu=0.5; values parse as JSON when they can.")
@click.option("--json", "as_json", is_flag=True, help="Print the contract's JSON (a list when --batch > 1).")
@click.option("--plot", "plot_dir", default=None, type=click.Path(file_okay=False), help="Write PNG figures here.")
@click.option("--rerun", "rerun_file", default=None, type=click.Path(dir_okay=False), help="Write a rerun recording (.rrd).")
def command(controller, plant, scenario, seconds, warmup, seed, batch, model, options, as_json, plot_dir, rerun_file):
    """Run CONTROLLER in closed loop with a plant under a scenario; print the paper's scores."""
    from bench.evaluate import evaluate
    from bench.tables import format_result
    from plants.fileio import check_writable

    if plot_dir:
        check_writable(plot_dir, "--plot", folder=True)
    if rerun_file:
        check_writable(rerun_file, "--rerun")
    ev = evaluate(controller, plant=plant, scenario=scenario, seconds=seconds, warmup=warmup, seed=seed,
                  batch=batch, model=model, options=parse_options(options))
    if plot_dir:
        from bench.plots import plot_evaluation

        for path in plot_evaluation(ev, plot_dir):
            info(f"wrote {path}")
    if rerun_file:
        from bench.recording import record_evaluation

        record_evaluation(ev, rerun_file)
        info(f"wrote {rerun_file}")
    if as_json:
        emit_json(ev.results[0] if batch == 1 else ev.results)
        return
    for res in ev.results:
        click.echo(format_result(res))
