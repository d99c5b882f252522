"""``avcbench diagnose DATA``: fit a least-squares FIR, study its validation residual, name and add the
effects it lacks, report the error before and after (the contract's ``diagnose --json``)."""
from __future__ import annotations

import os
import sys

# small dense least-squares problems: one BLAS thread is fastest, and fair to a shared machine
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import click  # noqa: E402

from bench.cliutil import emit_json, info  # noqa: E402


def _names(value: str | None, option: str) -> list[str] | None:
    if value is None:
        return None
    names = [v.strip() for v in value.split(",") if v.strip()]
    if not names:
        from plants.errors import BadInput

        raise BadInput(f"{option} {value!r}: give column names separated by commas")
    return names


@click.command(name="diagnose")
@click.argument("data", type=click.Path(dir_okay=False))
@click.option("--inputs", "inputs", default=None, help="Input columns, comma separated (default: x<digits>).")
@click.option("--outputs", "outputs", default=None, help="Output columns, comma separated (default: d<digits>).")
@click.option("--fs", "fs_hz", type=float, default=None, help="Sampling rate in Hz when DATA has no column t.")
@click.option("--taps", type=click.IntRange(min=1), default=50, show_default=True, help="FIR length of the baseline, samples.")
@click.option("--json", "as_json", is_flag=True, help="Print the diagnosis as one JSON document on stdout.")
@click.option("--report", "report_dir", type=click.Path(file_okay=False), default=None,
              help="Write report.md, diagnose.json and figures into this folder.")
def command(data, inputs, outputs, fs_hz, taps, as_json, report_dir):
    """Find what a linear FIR model leaves unexplained in DATA, and add it."""
    from plants.diagnose import diagnose
    from plants.fileio import check_writable
    from plants.measurements import load_measurement

    if report_dir is not None:
        check_writable(report_dir, "--report", folder=True)
    m = load_measurement(data, inputs=_names(inputs, "--inputs"), outputs=_names(outputs, "--outputs"),
                         fs_hz=fs_hz)
    header = [f"diagnose: {data}: {m.samples} samples at {m.fs_hz:g} Hz, inputs {', '.join(m.input_names)}, "
              f"outputs {', '.join(m.output_names)}"]

    def progress(line: str) -> None:
        # the header waits for the first line of the fit, so a record that diagnose refuses
        # gets the one error line and nothing before it
        while header:
            info(header.pop())
        info(line)

    diag = diagnose(m, taps=taps, progress=progress, full=True)
    doc = diag.doc
    if report_dir is not None:
        from plants.diagnose.report import write_report

        paths = write_report(diag, report_dir, source=str(data), taps=taps,
                             command="avcbench diagnose " + " ".join(sys.argv[2:]))
        info(f"report: {paths[-1]}")
    if as_json:
        emit_json(doc)
    else:
        click.echo(f"NMSE before (validation): {', '.join(f'{n}={v:.4g}' for n, v in zip(doc['outputs'], doc['nmse_before']))}")
        for e in doc["effects"]:
            where = e.get("input") or ",".join(e.get("channels", []))
            click.echo(f"  + {e['kind']} on {where} {e['params']}: "
                       f"{', '.join(f'{v:.4g}' for v in e['nmse_after'])}")
        if not doc["effects"]:
            click.echo("  no effect found")
        click.echo(f"NMSE after: {', '.join(f'{n}={v:.4g}' for n, v in zip(doc['outputs'], doc['nmse_after']))}")
    return 0
