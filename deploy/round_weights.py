"""Round an actor file's weight matrices to IEEE binary16 values, so that ``avcbench export`` stores them
as binary16 (half the bytes for the C kernel to stream) while the kernel still computes with exactly the
float32 weights PyTorch uses.

    python -m deploy.round_weights agents/policies/ddpg.pt --dtype float16 --out agents/policies/ddpg.pt

Each ``*.weight`` tensor of the actor becomes the nearest binary16 value of each weight (round to nearest
even), stored as float32 as before; biases, scales and every other field stay as they are. The rounded
file changes the policy slightly (about 2^-12 relative per weight), so it must be re-evaluated before it
replaces a shipped policy. Its ``provenance["rounding"]`` records the command, the source file's sha256,
and the largest relative and absolute weight changes; an earlier rounding record is kept under
``previous``. The output is written atomically (``--out`` may be the source file). A file whose weights
overflow binary16 (|w| > 65504) is refused, and nothing is written.
"""
from __future__ import annotations

import hashlib
import io
import shlex
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from agents.mlp import FORMAT, load_actor
from plants.errors import BadInput

DTYPES = {"float16": torch.float16}
BINARY16_MAX = 65504.0


def round_tensor(w: torch.Tensor, dtype: str = "float16") -> tuple[torch.Tensor, dict[str, Any]]:
    """The float32 tensor of the nearest ``dtype`` values of ``w`` (any shape), and a summary:
    max_rel_change (over nonzero weights, |w' - w| / |w|), max_abs_change, changed (count), flushed_to_zero
    (nonzero weights that became 0), subnormal (weights that became binary16 subnormals)."""
    w32 = w.detach().to(torch.float32)
    if not bool(torch.isfinite(w32).all()):
        raise ValueError("holds NaN or inf values")
    if w32.numel() and float(w32.abs().max()) > BINARY16_MAX:
        raise ValueError(f"has |w| up to {float(w32.abs().max()):.6g} > {BINARY16_MAX:g} (binary16 overflows)")
    r = w32.to(DTYPES[dtype]).to(torch.float32)
    a, b = w32.numpy().astype(np.float64), r.numpy().astype(np.float64)
    nz = a != 0
    rel = np.abs(b - a)[nz] / np.abs(a)[nz]
    tiny = np.finfo(np.float16).tiny
    return r, {"max_rel_change": float(rel.max()) if rel.size else 0.0,
               "max_abs_change": float(np.abs(b - a).max()) if a.size else 0.0,
               "changed": int(np.count_nonzero(a != b)), "size": int(a.size),
               "flushed_to_zero": int(np.count_nonzero(nz & (b == 0))),
               "subnormal": int(np.count_nonzero((b != 0) & (np.abs(b) < tiny)))}


def round_actor_file(src: str | Path, out: str | Path, *, dtype: str = "float16",
                     command: str | None = None) -> dict[str, Any]:
    """Write ``out``: the actor file ``src`` with every weight matrix rounded to ``dtype`` values (see the
    module docstring). Returns the rounding record also stored in the output's ``provenance["rounding"]``.
    Raises BadInput for an unreadable or foreign file, an unknown dtype, or weights that overflow."""
    from plants.fileio import atomic_write_bytes

    if dtype not in DTYPES:
        raise BadInput(f"--dtype {dtype!r}: expected one of {', '.join(DTYPES)}")
    src, out = Path(src), Path(out)
    load_actor(src)  # BadInput for a missing, truncated, foreign or mis-shaped file
    raw = src.read_bytes()
    payload = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    if payload.get("format") != FORMAT:
        raise BadInput(f"{src}: not an avcbench actor file (expected format {FORMAT!r})")
    state, tensors = {}, {}
    for name, value in payload["state_dict"].items():
        if str(name).endswith("weight"):
            try:
                state[name], tensors[name] = round_tensor(value, dtype)
            except ValueError as exc:
                raise BadInput(f"{src}: {name} {exc}; cannot round it to {dtype}") from None
        else:
            state[name] = value  # biases stay float32 (the kernel stores them as float32)
    prov = dict(payload.get("provenance") or {})
    record: dict[str, Any] = {
        "command": command or shlex.join(["python", "-m", "deploy.round_weights", str(src), "--dtype", dtype,
                                          "--out", str(out)]),
        "dtype": dtype, "what": "every *.weight tensor rounded to the nearest binary16 value (stored as float32); "
                                "biases, scales and the rest unchanged",
        "source_file": src.name, "source_sha256": hashlib.sha256(raw).hexdigest(),
        "max_rel_change": max((t["max_rel_change"] for t in tensors.values()), default=0.0),
        "max_abs_change": max((t["max_abs_change"] for t in tensors.values()), default=0.0),
        "tensors": tensors, "torch": str(torch.__version__),
    }
    if "rounding" in prov:
        record["previous"] = prov["rounding"]
    prov["rounding"] = record
    new = dict(payload)
    new["state_dict"] = state
    new["provenance"] = prov
    buf = io.BytesIO()
    torch.save(new, buf)
    # read the new file back as load_actor will, before anything is written
    check = torch.load(io.BytesIO(buf.getvalue()), map_location="cpu", weights_only=True)
    for name, value in check["state_dict"].items():
        if str(name).endswith("weight") and not torch.equal(value.to(DTYPES[dtype]).to(torch.float32), value):
            raise RuntimeError(f"{name}: not {dtype}-exact after rounding")  # cannot happen; a bug if it does
    atomic_write_bytes(out, buf.getvalue())
    return record


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m deploy.round_weights SRC [--dtype float16] --out DST``; exit 2 with one line on bad input."""
    import argparse

    argv = list(sys.argv[1:] if argv is None else argv)

    class _Parser(argparse.ArgumentParser):
        def error(self, message):  # one line, exit status 2 (the project's bad-input convention)
            print(f"round_weights: {message}", file=sys.stderr)
            raise SystemExit(2)

    parser = _Parser(prog="python -m deploy.round_weights", description=__doc__.split("\n\n")[0])
    parser.add_argument("src", help="actor file to read (avcbench-actor-v1)")
    parser.add_argument("--dtype", default="float16", help="target value set (float16)")
    parser.add_argument("--out", required=True, help="actor file to write (may be SRC; written atomically)")
    args = parser.parse_args(argv)
    try:
        record = round_actor_file(args.src, args.out, dtype=args.dtype,
                                  command=shlex.join(["python", "-m", "deploy.round_weights", *argv]))
    except BadInput as exc:
        print(f"round_weights: {exc}", file=sys.stderr)
        return 2
    changed = sum(t["changed"] for t in record["tensors"].values())
    total = sum(t["size"] for t in record["tensors"].values())
    print(f"wrote {args.out}: {changed} of {total} weights changed, max relative change "
          f"{record['max_rel_change']:.3g}, max absolute change {record['max_abs_change']:.3g} "
          f"(source sha256 {record['source_sha256'][:16]})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
