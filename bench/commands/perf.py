"""avcbench perf [--json] [--seconds S] [--repeats N] [--quick]"""
from __future__ import annotations

import click

from bench.cliutil import emit_json, info

MAX_SECONDS, MAX_REPEATS = 60.0, 100  # per timed run; a figure takes up to MAX_SECONDS x MAX_REPEATS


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

    if not 0 < seconds <= MAX_SECONDS:
        raise BadInput(f"--seconds must be > 0 and at most {MAX_SECONDS:g}, got {seconds}")
    if not 1 <= repeats <= MAX_REPEATS:
        raise BadInput(f"--repeats must be >= 1 and at most {MAX_REPEATS}, got {repeats}")
    kw = {}
    if quick:
        kw = dict(plant_batches=(1, 64), env_batches=(1,), rig_batches=(1,), per_row_batches=(64,),
                  memory_batch=64, identify_seconds=2.0, evaluate=False, controllers=(),
                  loop_models=("fir",), actor_batches=(1,))
        seconds, repeats = min(seconds, 0.05), 1
    rep = run_perf(seconds=seconds, repeats=repeats, cli=not no_cli, progress=info, **kw)
    if as_json:
        emit_json(rep)
    else:
        click.echo(format_report(rep))
