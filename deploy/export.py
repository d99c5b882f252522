"""The front of ``avcbench export``: resolve a controller name, refuse what cannot be expressed in C,
record the test vectors, generate the sources and write them.

    export_controller("ddpg", "out/ddpg")      # agents/policies/ddpg.pt
    export_controller("lqg", "out/lqg")        # designed on fir; fxlms / fxlms-fb adapt on fir/sim1 first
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

SHIPPED_POLICIES = ("ddpg", "td3", "sac", "ppo", "ddpg-dr", "td3-dr", "reinforce", "reinforce-bb")
# Linear controllers (deploy.linear_c): designed on the ``fir`` model; the adaptive ones adapt on fir/sim1
# for LINEAR_ADAPT_S seconds, then freeze; the test vectors are the frozen Python controller on fir/sim1.
LINEAR_CONTROLLERS = ("fxlms", "fxlms-fb", "lqg")
LINEAR_MODEL, LINEAR_PLANT, LINEAR_SCENARIO = "fir", "fir", "sim1"
LINEAR_ADAPT_S = 10.0
FADE_IN_SAMPLES = 500  # the recorded exciter fades in over 0.5 s
EXPORTABLE = SHIPPED_POLICIES + LINEAR_CONTROLLERS
TOP_PLANT, TOP_SCENARIO = "rig", "sim1"
MIN_STEPS, MAX_STEPS = 1000, 1_000_000  # test-vector steps: the ring wraps every 50; 1000 s at 1 kHz (~100 MB of C)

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
    path = Path(controller)
    if not path.exists():
        raise BadInput(f"CONTROLLER {controller}: neither a shipped policy ({', '.join(SHIPPED_POLICIES)}), "
                       f"a linear controller ({', '.join(LINEAR_CONTROLLERS)}) nor an existing checkpoint file")
    if not path.is_file():
        raise BadInput(f"CONTROLLER {controller}: is not a file")
    return path


def check_controller(controller: str) -> None:
    """Refuse a CONTROLLER that cannot be exported (before any slow work)."""
    if controller not in LINEAR_CONTROLLERS:
        path = resolve_actor_path(controller)
        _refuse_stochastic(path)
        load_actor(path)  # an unreadable or mis-shaped file


def check_options(prefix: str, steps: int, seed: int, weights: str) -> str:
    """Refuse bad export options (before any slow work); returns the checked prefix."""
    prefix = cgen.check_prefix(prefix)
    if weights not in mlp_c.WEIGHT_DTYPES:
        raise BadInput(f"--weights {weights!r}: expected one of {', '.join(mlp_c.WEIGHT_DTYPES)}")
    if steps < MIN_STEPS:
        raise BadInput(f"--steps {steps}: at least {MIN_STEPS} closed-loop steps are needed (the ring wraps every 50)")
    if steps > MAX_STEPS:
        raise BadInput(f"--steps {steps}: at most {MAX_STEPS:,} closed-loop steps (the vectors are C source)")
    if seed < 0:
        raise BadInput(f"--seed must be >= 0, got {seed}")
    return prefix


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
                      seed: int = 0, weights: str = "f32") -> dict[str, Any]:
    """Export CONTROLLER (a shipped policy name or an actor file) as C sources into ``out_dir``.

    steps: closed-loop test-vector length (1000 to 1,000,000; 10,000 by default). weights: the MLP kernel's weight
    storage: ``f32`` (the default: on the reference VM binary16 is 2x slower, see deploy/README.md), ``auto``
    (binary16 iff every weight is exactly representable in it, else float32), or ``f16`` (refused with
    BadInput, naming the first inexact weight, when not exact); the linear controllers ignore it.
    Returns the manifest (dict) with the list of files written. Raises BadInput for anything that cannot
    be exported; then nothing is written."""
    prefix = check_options(prefix, steps, seed, weights)
    if controller in LINEAR_CONTROLLERS:
        return export_linear(controller, out_dir, prefix=prefix, steps=steps, seed=seed)
    path = resolve_actor_path(controller)
    _refuse_stochastic(path)
    actor, meta = load_actor(path)
    if actor.observe != "sensors":
        raise BadInput(f"{path}: the actor observes the {actor.observe} estimate (internal model of "
                       f"{actor.observe_model!r}); the C kernel takes the sensors only and carries no model")
    mlp_c.resolve_weights_dtype(actor, weights)  # refuse --weights f16 on an inexact actor before the slow part
    name = str(meta.get("agent", "actor"))
    description = (f"{name} actor MLP {actor.obs_dim} -> {' -> '.join(str(h) for h in actor.hidden)} -> "
                   f"{actor.act_dim} (tanh), from {path.name}")
    inputs, drives = record_closed_loop(ActorController(actor, name=name), steps=steps, seed=seed)
    provenance = (f"{steps} closed-loop steps of agents.mlp.ActorController (PyTorch {torch.__version__}) "
                  f"from reset on deploy.vectors.TestPlant.random(seed={seed}), 52+55+58 Hz exciter")
    files, manifest = mlp_c.generate(actor, prefix, inputs, drives, description=description,
                                     vectors_provenance=provenance, weights=weights)
    manifest.update({"controller": controller, "source_file": path.name, "seed": seed,
                     "vector_drive_rms_v": float(np.sqrt(np.mean(drives.astype(np.float64) ** 2))),
                     "vector_sensor_rms_v": float(np.sqrt(np.mean(inputs.astype(np.float64) ** 2)))})
    written = cgen.write_sources(out_dir, files, manifest)
    manifest["files"] = sorted(p.name for p in written)
    manifest["out"] = str(out_dir)
    return manifest


def frozen_linear_controller(controller: str, seed: int = 0, adapt_s: float = LINEAR_ADAPT_S):
    """Build ``fxlms``, ``fxlms-fb`` or ``lqg`` with its default options on the ``fir`` design model; the
    adaptive two run ``adapt_s`` seconds on fir/sim1 (exciter seed ``seed``) and are then frozen.
    Returns (controller, the plant it was adapted on, a one-line description of how it was made)."""
    from agents.base import DesignContext
    from agents.registry import make_controller
    from deploy.vectors import run_on_plant
    from plants.registry import make_plant
    from plants.scenarios import make_scenario

    ctx = DesignContext(model=LINEAR_MODEL, plant=LINEAR_PLANT, scenario=LINEAR_SCENARIO, batch_size=1, seed=seed)
    ctrl = make_controller(controller, ctx)
    plant = make_plant(LINEAR_PLANT, batch_size=1, seed=seed)
    if controller == "lqg":
        return ctrl, plant, f"lqg designed on model {LINEAR_MODEL} (default options)"
    n = int(round(adapt_s * ctx.fs_hz))
    x0 = make_scenario(LINEAR_SCENARIO, ctx.fs_hz).drive(n, ctx.fs_hz, seed=seed, batch=1)[0]
    run_on_plant(ctrl, plant, x0)
    if ctrl.info()["diverged"]:
        raise RuntimeError(f"{controller} diverged during its {adapt_s:g} s adaptation on {LINEAR_PLANT}/{LINEAR_SCENARIO}")
    ctrl.freeze()
    return ctrl, plant, (f"{controller} (default options, model {LINEAR_MODEL}) adapted {adapt_s:g} s on "
                         f"{LINEAR_PLANT}/{LINEAR_SCENARIO} (seed {seed}), then frozen")


def export_linear(controller: str, out_dir: str | Path, *, prefix: str = "avc", steps: int = 10_000,
                  seed: int = 0, adapt_s: float = LINEAR_ADAPT_S) -> dict[str, Any]:
    """Export ``fxlms`` (FIR bank on x0), ``fxlms-fb`` (FIR bank in IMC form) or ``lqg`` (state space in
    observer form with the applied-drive history) as C sources. The test vectors: ``steps`` closed-loop
    samples of the frozen Python controller from reset on fir/sim1 (exciter seed ``seed + 1``)."""
    from deploy import linear_c
    from deploy.vectors import run_on_plant
    from plants.scenarios import make_scenario

    if controller not in LINEAR_CONTROLLERS:
        raise BadInput(f"CONTROLLER {controller}: not a linear controller ({', '.join(LINEAR_CONTROLLERS)})")
    ctrl, plant, made = frozen_linear_controller(controller, seed=seed, adapt_s=adapt_s)
    fs = plant.fs_hz
    x0 = make_scenario(LINEAR_SCENARIO, fs).drive(steps, fs, seed=seed + 1, batch=1)[0]
    # a raised-cosine fade-in: switched on abruptly, the tones' broadband onset rings the identified plant's
    # large out-of-band gains up to ~20 V at the sensors (beyond the +-10 V ADC), where a float32 input's
    # last bit is 2e-6 V and round-off, not the kernel, would set the error
    fade = min(FADE_IN_SAMPLES, steps // 4)
    x0[:fade] *= 0.5 - 0.5 * np.cos(np.pi * np.arange(fade) / fade)
    inputs, drives = run_on_plant(ctrl, plant, x0, record=True)
    if ctrl.info().get("diverged"):
        raise RuntimeError(f"{controller}: the frozen controller tripped its divergence guard while recording")
    provenance = (f"{steps} closed-loop steps of the frozen Python {controller} from reset on "
                  f"{LINEAR_PLANT}/{LINEAR_SCENARIO} (exciter seed {seed + 1}, faded in over {fade} samples); {made}")
    # replayed in closed loop through the plant's secondary paths: the fxlms-fb and lqg compensators are
    # unstable on their own (IMC / internal-model poles on the tones), stable only in their loop
    common = dict(prefix=prefix, provenance=provenance, loop=plant.weights[:, 1:, :])
    if controller == "fxlms":
        manifest = linear_c.export_fir_bank(ctrl.effective_filters(0), out_dir, controller, inputs, drives,
                                            source="reference", **common)
    elif controller == "fxlms-fb":
        w, g = ctrl.effective_imc(0)
        manifest = linear_c.export_fir_bank(w, out_dir, controller, inputs, drives, source="sensors",
                                            secondary=g, **common)
    else:
        a, b, c, d, f, bf, df = ctrl.observer_form()
        manifest = linear_c.export_state_space(a, b, c, d, out_dir, controller, inputs, drives,
                                               drive_history=(f, bf, df), **common)
    extra = {"controller": controller, "seed": seed, "made": made,
             "vector_drive_rms_v": float(np.sqrt(np.mean(drives.astype(np.float64) ** 2))),
             "vector_sensor_rms_v": float(np.sqrt(np.mean(inputs[:, :4].astype(np.float64) ** 2)))}
    manifest.update(extra)
    # the manifest on disk gets the same fields
    cgen.write_sources(out_dir, {}, {k: v for k, v in manifest.items() if k != "files"})
    manifest["out"] = str(out_dir)
    return manifest
