"""avcbench bench SUITE [--backend local|ray] [--out DIR] [--leaderboard DIR] [--rerun DIR] [--check]
[--jobs N] [--json]"""
from __future__ import annotations

import shlex

import click

from bench.cliutil import emit_json, info


@click.command(name="bench")
@click.argument("suite")
@click.option("--backend", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="local: a process pool on this machine; ray: Ray tasks ($RAY_ADDRESS, else a local Ray).")
@click.option("--out", "out_dir", default=None, type=click.Path(file_okay=False),
              help="Cell cache and aggregate (default runs/bench/SUITE).")
@click.option("--leaderboard", "lb_dir", default="leaderboard", show_default=True, type=click.Path(file_okay=False),
              help="Where the leaderboard is written (with --check: the committed one compared against).")
@click.option("--rerun", "rerun_dir", default=None, type=click.Path(file_okay=False),
              help="Write a rerun recording (.rrd) per cell here.")
@click.option("--check", is_flag=True,
              help="Write the leaderboard under OUT/leaderboard and fail when it differs from the committed one "
                   "beyond the tolerance, or a controller is below its floor.")
@click.option("--jobs", default=2, show_default=True, type=int, help="Parallel workers (1: in this process).")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")
def command(suite, backend, out_dir, lb_dir, rerun_dir, check, jobs, as_json):
    """Run SUITE (a name in bench/suites, or a .yaml path) and write its leaderboard.

    Finished cells are cached by a content hash in OUT/cells, so a re-run only runs what changed and an
    interrupted run resumes. Exit status 1 when a cell failed or --check found a difference."""
    from pathlib import Path

    from bench import check as chk
    from bench.leaderboard import write_leaderboard
    from bench.runner import check_run, run_suite
    from bench.suite import load_suite
    from plants.fileio import make_folder

    s = load_suite(suite)          # refuses bad suites before anything runs
    out = Path(out_dir) if out_dir else Path("runs") / "bench" / s.name
    check_run(s, backend, jobs)
    # refused before the run, not after it: a missing committed leaderboard, a place that cannot be written
    if check:
        chk.load_results(Path(lb_dir) / s.leaderboard.results)
    make_folder(out, "--out")
    if not check:
        make_folder(lb_dir, "--leaderboard")
    if rerun_dir is not None:
        make_folder(rerun_dir, "--rerun")
    info(f"suite {s.name} ({s.path}): {len(s.cells)} cells; out {out}")
    for label, reason in s.unavailable.items():
        info(f"unavailable: {label}: {reason}")
    run = run_suite(s, out, backend=backend, jobs=jobs, rerun_dir=rerun_dir, progress=True)
    info(f"{run.ran} cells run, {run.cached} cached, {run.count('failed')} failed, "
         f"{run.count('unavailable')} unavailable, in {run.seconds_wall:.1f} s")
    parts = ["avcbench", "bench", suite]
    if backend != "local":
        parts += ["--backend", backend]
    if out_dir:
        parts += ["--out", out_dir]
    if lb_dir != "leaderboard":
        parts += ["--leaderboard", lb_dir]
    if check:
        parts.append("--check")
    cmdline = " ".join(shlex.quote(str(a)) for a in parts)   # what reproduces these tables
    target = out / "leaderboard" if check else Path(lb_dir)
    paths = write_leaderboard(run, target, cmdline)
    info(f"wrote the leaderboard: {paths[0]}")
    problems = []
    if check:
        committed = chk.load_results(Path(lb_dir) / s.leaderboard.results)
        new = chk.load_results(target / s.leaderboard.results)
        problems = chk.compare(new, committed) + chk.check_floors(new, s.floors)
        for p in problems:
            info(f"check: {p}")
        info(f"check: {len(problems)} problem(s) against {Path(lb_dir) / s.leaderboard.results} "
             f"({chk.TOLERANCE_TEXT}; {len(s.floors)} floors)")
    for r in run.failed:
        info(f"failed: {r['cell']['controller']['label']} / {r['cell']['plant']} / {r['cell']['scenario']} / "
             f"seed {r['cell']['seed']}: {r.get('error')}")
    if as_json:
        emit_json({"suite": s.name, "cells": len(s.cells), "ran": run.ran, "cached": run.cached,
                   "failed": run.count("failed"), "unavailable": run.count("unavailable"),
                   "seconds_wall": round(run.seconds_wall, 3), "out": str(out),
                   "leaderboard": [str(p) for p in paths], "check_problems": problems if check else None})
    return 1 if (run.failed or problems) else 0
