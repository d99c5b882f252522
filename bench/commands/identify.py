"""avcbench identify [DATA ...] [--taps N] [--method lms|nlms|ls] [--out PLANT] [--json]"""
from __future__ import annotations

import click

from bench.cliutil import emit_json, info


@click.command(name="identify")
@click.argument("data", nargs=-1, type=click.Path(dir_okay=False))
@click.option("--taps", default=50, show_default=True, type=click.IntRange(min=1), help="FIR taps per path.")
@click.option("--method", default="ridge", show_default=True, type=click.Choice(["lms", "nlms", "ls", "ridge"]),
              help="lms: the paper's update; nlms: normalised; ls: batch least squares; ridge: LS with a "
                   "small Tikhonov penalty (bounded out-of-band gains; see plants/identify.py).")
@click.option("--mu", default=None, type=float, help="(N)LMS step size (default: see plants/identify.py).")
@click.option("--epochs", default=None, type=click.IntRange(min=1, max=1000), help="(N)LMS passes over the data.")
@click.option("--out", "out", default=None, type=click.Path(dir_okay=False), help="Write the plant file (.npz) here.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document (contract: identify --json).")
def command(data, taps, method, mu, epochs, out, as_json):
    """Identify the 5-in/4-out FIR plant. No DATA: the shipped rig records (plants/data/rig_x*.npz).
    NMSE per path is measured on the held-out last 30 % of each record."""
    import sys

    import numpy as np

    from plants.base import INPUT_NAMES, OUTPUT_NAMES
    from plants.errors import BadInput
    from plants.fir import save_plant_file
    from plants.identify import DEFAULT_EPOCHS, identify, shipped_records
    from plants.measurements import load_measurement

    for option, value in (("--mu", mu), ("--epochs", epochs)):
        if value is not None and method not in ("lms", "nlms"):
            raise BadInput(f"{option} applies to --method lms or nlms, not {method}")
    if out:
        from plants.fileio import check_writable

        check_writable(out, "--out")
    records = [load_measurement(p, min_samples=2 * taps) for p in data] if data else shipped_records()
    result = identify(records, taps=taps, method=method, mu=mu, epochs=epochs or DEFAULT_EPOCHS)
    if out:
        cmd = "avcbench identify " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["identify"] else "avcbench identify"
        save_plant_file(out, result.weights, records[0].fs_hz, method,
                        f"made by `{cmd}` from {', '.join(str(r.path).split('/')[-1] for r in records)}",
                        nmse=result.nmse)
    if as_json:
        emit_json(result.to_json())
        return
    worst = np.nanmax(result.nmse)
    click.echo(f"method {method}, {taps} taps, {result.seconds:.2f} s; held-out NMSE per path (%):")
    click.echo("      " + "".join(f"{n:>8}" for n in INPUT_NAMES))
    for j, name in enumerate(OUTPUT_NAMES):
        click.echo(f"{name:>6}" + "".join(f"{100 * v:8.2f}" for v in result.nmse[j]))
    click.echo(f"worst {100 * worst:.2f} % ({'all below' if worst < 0.2 else 'NOT all below'} the paper's 20 %)")
    if out:
        info(f"wrote {out}")
