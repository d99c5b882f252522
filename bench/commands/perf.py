"""avcbench perf [--json] [--seconds S] [--repeats N] [--quick]"""
from __future__ import annotations

import click

from bench.cliutil import emit_json, info


@click.command(name="perf")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document (the contract's keys and more).")
@click.option("--seconds", default=0.3, show_default=True, type=float, help="Length of one timed run (s).")
@click.option("--repeats", default=3, show_default=True, type=int, help="Timed runs per figure (the median is reported).")
@click.option("--quick", is_flag=True, help="Small sizes and short runs (a smoke test, not a benchmark).")
@click.option("--no-cli", "no_cli", is_flag=True, help="Skip timing `avcbench evaluate` as a separate process.")
def command(as_json, seconds, repeats, quick, no_cli):
    """Throughput figures: plant and environment steps/s, identification time, peak memory, evaluate time."""
    from bench.perf import format_report, run_perf
    from plants.errors import BadInput

    if not seconds > 0:
        raise BadInput(f"--seconds must be > 0, got {seconds}")
    if repeats < 1:
        raise BadInput(f"--repeats must be >= 1, got {repeats}")
    kw = {}
    if quick:
        kw = dict(plant_batches=(1, 64), env_batches=(1,), rig_batches=(1,), per_row_batches=(64,),
                  memory_batch=64, identify_seconds=2.0, evaluate=False, controllers=(),
                  loop_models=("fir",))
        seconds, repeats = min(seconds, 0.05), 1
    rep = run_perf(seconds=seconds, repeats=repeats, cli=not no_cli, progress=info, **kw)
    if as_json:
        emit_json(rep)
    else:
        click.echo(format_report(rep))
