"""The front of ``avcbench export``: resolve a controller name, refuse what cannot be expressed in C,
record the test vectors, generate the sources and write them.

    export_controller("ddpg", "out/ddpg")      # agents/policies/ddpg.pt
    export_controller("runs/my_actor.pt", "out/mine", prefix="mine")
    top_controller("leaderboard/results.json") # the leaderboard's best exportable controller
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

import agents
from agents.mlp import FORMAT as ACTOR_FORMAT
from agents.mlp import ActorController, load_actor
from deploy import cgen, mlp_c
from deploy.vectors import record_closed_loop
from plants.errors import BadInput

SHIPPED_POLICIES = ("ddpg", "td3", "sac", "ppo", "ddpg-dr", "td3-dr")
# Linear controllers: generators exist (deploy.linear_c); the CLI wiring waits for their frozen matrices.
LINEAR_CONTROLLERS = ("fxlms", "fxlms-fb", "lqg")
EXPORTABLE = SHIPPED_POLICIES
TOP_PLANT, TOP_SCENARIO = "rig", "sim1"

# Keys that mark a stochastic policy file (a distribution head) rather than a deterministic actor.
_STOCHASTIC_MARKERS = ("log_std", "logstd", "log_sigma", "scale_head", "std_head", "distribution", "dist")


def policies_dir() -> Path:
    return Path(agents.__file__).parent / "policies"


def resolve_actor_path(controller: str) -> Path:
    """A shipped policy name (``ddpg`` ... ``td3-dr``) -> ``agents/policies/NAME.pt``; else a file path."""
    if controller in SHIPPED_POLICIES:
        path = policies_dir() / f"{controller}.pt"
        if not path.is_file():
            raise BadInput(f"no shipped policy {controller} ({path} is missing; train one with "
                           f"avcbench train {controller.split('-')[0]} ...)")
        return path
    if controller in LINEAR_CONTROLLERS:
        raise BadInput(f"CONTROLLER {controller}: exporting the linear controllers from the command line is not "
                       f"wired yet (use deploy.linear_c.export_state_space / export_fir_bank)")
    path = Path(controller)
    if not path.exists():
        raise BadInput(f"CONTROLLER {controller}: neither a shipped policy ({', '.join(SHIPPED_POLICIES)}) "
                       f"nor an existing checkpoint file")
    if not path.is_file():
        raise BadInput(f"CONTROLLER {controller}: is not a file")
    return path


def _refuse_stochastic(path: Path) -> None:
    """A policy that outputs a distribution (loc and scale, log_std, ...) without a deterministic mean
    actor in the avcbench actor format cannot be exported; say so instead of a shape error."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        return  # load_actor gives the unreadable-file message
    if not isinstance(payload, dict):
        return
    state = payload.get("state_dict") if isinstance(payload.get("state_dict"), dict) else payload
    keys = [str(k).lower() for k in list(payload) + list(state)]
    stochastic = any(m in k for k in keys for m in _STOCHASTIC_MARKERS) or payload.get("stochastic") is True
    if payload.get("format") == ACTOR_FORMAT and not stochastic:
        last = [v for k, v in state.items() if str(k).endswith("weight") and hasattr(v, "shape")]
        act_dim = payload.get("act_dim", 4)
        if last and tuple(last[-1].shape)[:1] == (2 * int(act_dim),):
            stochastic = True  # a loc-and-scale head: 2 * act_dim outputs
    if stochastic:
        raise BadInput(f"{path}: a stochastic policy (distribution parameters) without its deterministic mean "
                       f"actor; export needs an {ACTOR_FORMAT!r} file holding the mean network")


def top_controller(results_json_path: str | Path) -> str:
    """The exportable controller with the best worst-case PSD-peak reduction on plant ``rig``,
    scenario ``sim1``, in a leaderboard ``results.json``.

    Accepted layouts: ``{CONTROLLER: {PLANT: {SCENARIO: RECORD}}}``, optionally under a top-level
    ``"results"`` key, where RECORD is an ``evaluate --json`` document (``psd_peaks[*].reduction_pct``) or
    holds a number ``worst_psd_peak_reduction_pct``. Worst case = the minimum over sensors and tones."""
    path = Path(results_json_path)
    if not path.is_file():
        raise BadInput(f"--top: {path} does not exist yet (run avcbench bench ... to write the leaderboard)")
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise BadInput(f"--top: {path} is not readable JSON ({exc})") from None
    table = doc.get("results", doc) if isinstance(doc, dict) else None
    if not isinstance(table, dict):
        raise BadInput(f"--top: {path} does not map controllers to results")
    scores: dict[str, float] = {}
    for name, by_plant in table.items():
        if name not in EXPORTABLE or not isinstance(by_plant, dict):
            continue
        record = (by_plant.get(TOP_PLANT) or {}).get(TOP_SCENARIO) if isinstance(by_plant.get(TOP_PLANT), dict) else None
        if not isinstance(record, dict):
            continue
        if isinstance(record.get("worst_psd_peak_reduction_pct"), (int, float)):
            scores[name] = float(record["worst_psd_peak_reduction_pct"])
        elif isinstance(record.get("psd_peaks"), list) and record["psd_peaks"]:
            try:
                scores[name] = min(float(pk["reduction_pct"]) for pk in record["psd_peaks"])
            except (KeyError, TypeError, ValueError):
                raise BadInput(f"--top: {path}: {name}/{TOP_PLANT}/{TOP_SCENARIO}: psd_peaks without reduction_pct") from None
    if not scores:
        raise BadInput(f"--top: {path} has no exportable controller ({', '.join(EXPORTABLE)}) "
                       f"scored on plant {TOP_PLANT}, scenario {TOP_SCENARIO}")
    return max(sorted(scores), key=lambda k: scores[k])  # ties: alphabetical first


def export_controller(controller: str, out_dir: str | Path, *, prefix: str = "avc", steps: int = 10_000,
                      seed: int = 0) -> dict[str, Any]:
    """Export CONTROLLER (a shipped policy name or an actor file) as C sources into ``out_dir``.

    steps: closed-loop test-vector length (>= 1000; 10,000 by default). Returns the manifest (dict)
    with the list of files written. Raises BadInput for anything that cannot be exported; then nothing
    is written."""
    prefix = cgen.check_prefix(prefix)
    if steps < 1000:
        raise BadInput(f"--steps {steps}: at least 1000 closed-loop steps are needed (the ring wraps every 50)")
    path = resolve_actor_path(controller)
    _refuse_stochastic(path)
    actor, meta = load_actor(path)
    name = str(meta.get("agent", "actor"))
    description = (f"{name} actor MLP {actor.obs_dim} -> {' -> '.join(str(h) for h in actor.hidden)} -> "
                   f"{actor.act_dim} (tanh), from {path.name}")
    inputs, drives = record_closed_loop(ActorController(actor, name=name), steps=steps, seed=seed)
    provenance = (f"{steps} closed-loop steps of agents.mlp.ActorController (PyTorch {torch.__version__}) "
                  f"from reset on deploy.vectors.TestPlant.random(seed={seed}), 52+55+58 Hz exciter")
    files, manifest = mlp_c.generate(actor, prefix, inputs, drives, description=description,
                                     vectors_provenance=provenance)
    manifest.update({"controller": controller, "source_file": path.name, "seed": seed,
                     "vector_drive_rms_v": float(np.sqrt(np.mean(drives.astype(np.float64) ** 2))),
                     "vector_sensor_rms_v": float(np.sqrt(np.mean(inputs.astype(np.float64) ** 2)))})
    written = cgen.write_sources(out_dir, files, manifest)
    manifest["files"] = sorted(p.name for p in written)
    manifest["out"] = str(out_dir)
    return manifest
