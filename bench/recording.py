"""The signals of one evaluation as a rerun recording (``.rrd``) for interactive inspection.

``record_evaluation(ev, path)`` writes, for every batch row r (entity prefix ``row{r}/``, only
``row0`` when B = 1 ... B), on the timeline ``time`` (seconds from the start of the run, 1 kHz):

- ``row{r}/sensors/d{j}/uncontrolled`` and ``.../controlled``: sensor j in V;
- ``row{r}/drives/x{j}``: actuator drive j in V (after the +-2 V clipping), and
  ``row{r}/drives/limit_pos`` / ``limit_neg``: the limits;
- ``row{r}/exciter/x0``: the exciter drive in V;
- ``summary``: the evaluation's result as a text document (the contract's JSON).

Everything is sent as columns (``rr.send_columns`` with ``rr.TimeColumn`` and ``rr.Scalars``), into a
``rr.RecordingStream`` saved to a temporary file beside ``path`` and then renamed onto it. Open it
with ``rerun FILE``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

APPLICATION_ID = "avcbench"


def record_evaluation(ev, path, rows=None) -> Path:
    """Write ``ev`` (a ``bench.evaluate.Evaluation``) to the .rrd file ``path``; return the path.

    rows: batch rows to record (default: all)."""
    import rerun as rr

    from agents.base import DRIVE_LIMIT_V
    from plants.fileio import atomic_path

    path = Path(path)
    unc, ctl = ev.uncontrolled, ev.controlled
    b, t = unc.x0.shape
    rows = range(b) if rows is None else list(rows)
    res0 = ev.results[0]
    fs = float(res0["fs"])
    times = np.arange(t) / fs
    with atomic_path(path, suffix=".rrd") as tmp:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"{res0['controller']}-{res0['plant']}-{res0['scenario']}-{res0['seed']}")
        rec.save(str(tmp))
        rec.send_recording_name(f"{res0['controller']} on {res0['plant']}, {res0['scenario']}"
                                + (" (emulated experiment)" if res0["plant"] == "rig" else ""))
        index = [rr.TimeColumn("time", duration=times)]

        def send(entity: str, values: np.ndarray) -> None:
            rec.send_columns(entity, indexes=index, columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)))

        for r in rows:
            p = f"row{r}"
            for j in range(unc.sensors.shape[2]):
                send(f"{p}/sensors/d{j + 1}/uncontrolled", unc.sensors[r, :, j])
                send(f"{p}/sensors/d{j + 1}/controlled", ctl.sensors[r, :, j])
            for j in range(ctl.drives.shape[2]):
                send(f"{p}/drives/x{j + 1}", ctl.drives[r, :, j])
            send(f"{p}/drives/limit_pos", np.full(t, DRIVE_LIMIT_V))
            send(f"{p}/drives/limit_neg", np.full(t, -DRIVE_LIMIT_V))
            send(f"{p}/exciter/x0", unc.x0[r])
        rec.log("summary", rr.TextDocument("```json\n" + json.dumps(ev.results, indent=2, allow_nan=False) + "\n```",
                                           media_type=rr.MediaType.MARKDOWN), static=True)
        rec.flush()
        rec.disconnect()
    return path
