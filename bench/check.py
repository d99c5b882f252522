"""The leaderboard check CI runs: a regenerated ``results.json`` against the committed one, and each
shipped controller against its recorded score floor (the suite's ``floors``).

Tolerance (stated, and printed with every difference): reductions and PSD-peak numbers in % may move
by at most ``PCT_TOL`` percentage points, the fraction of the bound by ``FRACTION_TOL``, the actuator
peak by ``VOLT_TOL`` V; counts, stability and the set of rows must match exactly. Results are
bit-identical on one machine, so any difference beyond these is a change of numbers that needs a
deliberate commit of the regenerated leaderboard.

Standalone: ``python -m bench.check NEW_RESULTS.json COMMITTED_RESULTS.json``.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from plants.errors import BadInput

PCT_TOL = 0.5        # percentage points, for every *_pct number
FRACTION_TOL = 0.01  # bound_fraction
VOLT_TOL = 1e-3      # actuator_max_abs_v, V
TOLERANCE_TEXT = (f"reductions within {PCT_TOL} percentage points, fraction of bound within {FRACTION_TOL}, "
                  f"actuator peak within {VOLT_TOL} V; rows, counts and stability exact")
IGNORED = {"kind", "freq_hz"}


def _tol(key: str) -> float | None:
    if key.endswith("_pct"):
        return PCT_TOL
    if key == "bound_fraction":
        return FRACTION_TOL
    if key.endswith("_v"):
        return VOLT_TOL
    return None


def _diff(new, old, where: str, key: str, out: list) -> None:
    if isinstance(old, dict) and isinstance(new, dict):
        for k in sorted(set(old) | set(new)):
            if k in IGNORED:
                continue
            if k not in new:
                out.append(f"{where}/{k}: in the committed leaderboard, missing from the regenerated one")
            elif k not in old:
                out.append(f"{where}/{k}: new (not in the committed leaderboard)")
            else:
                _diff(new[k], old[k], f"{where}/{k}", k, out)
        return
    if isinstance(old, list) and isinstance(new, list):
        if len(old) != len(new):
            out.append(f"{where}: {len(new)} entries, committed {len(old)}")
            return
        for i, (a, b) in enumerate(zip(new, old)):
            _diff(a, b, f"{where}[{i}]", key, out)
        return
    tol = _tol(key)
    num = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
    if tol is not None and num(new) and num(old):
        if abs(new - old) > tol:
            out.append(f"{where}: {new:.4g}, committed {old:.4g} (tolerance {tol:g})")
    elif new != old:
        out.append(f"{where}: {new!r}, committed {old!r}")


def compare(new: dict, old: dict) -> list:
    """Differences (one line each) between a regenerated and the committed ``results.json``:
    every number under ``results`` and ``groups``, the unavailable and failed rows."""
    out: list = []
    if new.get("suite") != old.get("suite"):
        out.append(f"suite: {new.get('suite')!r}, committed {old.get('suite')!r}")
    if new.get("evaluation") != old.get("evaluation"):
        out.append(f"evaluation settings: {new.get('evaluation')}, committed {old.get('evaluation')}")
    for section in ("results", "groups"):
        _diff(new.get(section, {}), old.get(section, {}), section, section, out)
    if sorted(new.get("unavailable", {})) != sorted(old.get("unavailable", {})):
        out.append(f"unavailable controllers: {sorted(new.get('unavailable', {}))}, "
                   f"committed {sorted(old.get('unavailable', {}))}")
    return out


def check_floors(doc: dict, floors: list) -> list:
    """Each floor (``bench.suite.Floor``) against the regenerated results: one line per violation."""
    out = []
    for fl in floors:
        agg = doc.get("results", {}).get(fl.controller, {}).get(fl.plant, {}).get(fl.scenario)
        if agg is None:
            out.append(f"{fl.where}: {fl.controller} on {fl.plant}/{fl.scenario} has no result "
                       f"(floor {fl.metric} >= {fl.min:g})")
            continue
        v = agg.get(fl.metric)
        if v is None or v < fl.min or agg.get("unstable"):
            shown = "n/a" if v is None else f"{v:.2f}"
            out.append(f"{fl.where}: {fl.controller} on {fl.plant}/{fl.scenario}: {fl.metric} = {shown}"
                       + (" (unstable)" if agg.get("unstable") else "") + f", below its floor {fl.min:g}")
    return out


def load_results(path: str | Path) -> dict:
    p = Path(path)
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise BadInput(f"leaderboard results {p} does not exist (run `avcbench bench SUITE` and commit it)") from None
    except OSError as exc:
        raise BadInput(f"leaderboard results {p}: cannot read it ({exc.strerror or type(exc).__name__})") from None
    except ValueError as exc:
        raise BadInput(f"leaderboard results {p}: not valid JSON ({exc})") from None


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m bench.check NEW_RESULTS.json COMMITTED_RESULTS.json", file=sys.stderr)
        return 2
    try:
        diffs = compare(load_results(argv[0]), load_results(argv[1]))
    except BadInput as exc:
        print(f"bench.check: error: {exc}", file=sys.stderr)
        return 2
    for d in diffs:
        print(d)
    print(f"{len(diffs)} difference(s) beyond the tolerance ({TOLERANCE_TEXT})")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
