"""The deterministic actor network shared by every RL agent, its file format, and the controller
that runs a frozen actor in the loop.

Observation layout (200 values): the last 50 samples of the 4 sensors, newest first, time-major:
``obs[4*k + j]`` = sensor j+1 at lag k (k = 0 is the newest sample y(n-1)), in volts.
The network sees ``obs * obs_scale`` and its last layer is tanh, scaled by ``action_scale_v``
(2 V), so actions never leave +-2 V.

File (``torch.save`` of a plain dict, loaded with ``weights_only=True``):
    {"format": "avcbench-actor-v1", "agent": "ddpg", "obs_dim": 200, "act_dim": 4,
     "hidden": [200, 200, 200], "activation": "tanh", "obs_scale": float, "action_scale_v": 2.0,
     "state_dict": {"net.0.weight": ..., ...}, "provenance": {"command": str, "seed": int, ...}}
An actor trained on the internal-model observation (``agents.imc``) also carries
``"observe": {"kind": "disturbance", "model": "fir"}``: its 200 inputs are the disturbance estimate's
history, built with that design model; a file without the key observes the sensors.
"""
from __future__ import annotations

import hashlib
import io
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from agents.base import DRIVE_LIMIT_V, N_ACTUATORS, N_SENSORS, Controller
from agents.imc import OBSERVE, DisturbanceObserver
from plants.errors import BadInput

HISTORY = 50
OBS_DIM = HISTORY * N_SENSORS
FORMAT = "avcbench-actor-v1"


class ActorMLP(nn.Module):
    """obs (..., 200) V -> drives (..., 4) V in [-action_scale_v, action_scale_v].

    ``net`` is Linear/tanh blocks ending in Linear; forward applies obs_scale, net, tanh, scale."""

    def __init__(self, obs_dim: int = OBS_DIM, act_dim: int = N_ACTUATORS, hidden=(200, 200, 200),
                 obs_scale: float = 1.0, action_scale_v: float = DRIVE_LIMIT_V):
        super().__init__()
        layers: list[nn.Module] = []
        last = obs_dim
        for width in hidden:
            layers += [nn.Linear(last, width), nn.Tanh()]
            last = width
        layers.append(nn.Linear(last, act_dim))
        self.net = nn.Sequential(*layers)
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(hidden)
        self.obs_scale = float(obs_scale)
        self.action_scale_v = float(action_scale_v)
        self.observe = "sensors"        # or "disturbance": the internal-model observation (agents.imc)
        self.observe_model: str | None = None   # the design model of that observation

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.ndim < 1 or obs.shape[-1] != self.obs_dim:
            raise BadInput(f"observation must have {self.obs_dim} values per row (50 samples x 4 sensors), "
                           f"got shape {tuple(obs.shape)}")
        return torch.tanh(self.net(obs * self.obs_scale)) * self.action_scale_v


class FrozenForward:
    """``actor(obs)`` of a frozen actor, bit for bit, at a third of the cost per call at B = 1 (~50 against
    ~150-230 us on the 2-core VM): the actor's own torch kernels without module dispatch or autograd
    (``nn.Linear`` on a 2-D input is ``addmm(bias, x, weight.t())``; tanh in place on each output), and the
    two scalings as float32 products in numpy, as torch makes them (a float32 tensor times a Python float
    is a float32 product). The weights are views of the actor's: build it after the last update.

    Call: obs (B, 200) float32 V -> drives (B, 4) float64 V."""

    def __init__(self, actor: ActorMLP):
        self.layers = [(m.bias.detach(), m.weight.detach().t()) for m in actor.net if isinstance(m, nn.Linear)]
        self.obs_scale = np.float32(actor.obs_scale)
        self.action_scale_v = np.float32(actor.action_scale_v)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        h = torch.from_numpy(obs * self.obs_scale)
        for bias, weight_t in self.layers:
            h = torch.addmm(bias, h, weight_t).tanh_()      # the last layer too: forward ends in tanh
        return (h.numpy() * self.action_scale_v).astype(np.float64)


def save_actor(path: str | Path, actor: ActorMLP, agent: str, provenance: dict[str, Any]) -> None:
    """Write an actor file atomically (see the module docstring for the format)."""
    from plants.fileio import atomic_write_bytes

    payload = {
        "format": FORMAT, "agent": agent, "obs_dim": actor.obs_dim, "act_dim": actor.act_dim,
        "hidden": list(actor.hidden), "activation": "tanh", "obs_scale": actor.obs_scale,
        "action_scale_v": actor.action_scale_v,
        "state_dict": {k: v.detach().to(torch.float32).contiguous() for k, v in actor.state_dict().items()},
        "provenance": provenance,
    }
    if actor.observe != "sensors":
        payload["observe"] = {"kind": actor.observe, "model": actor.observe_model}
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_actor(path: str | Path) -> tuple[ActorMLP, dict[str, Any]]:
    """Read an actor file; a missing, truncated, foreign or mis-shaped file raises ``BadInput``.

    Returns (actor in eval mode, float32; the file's metadata without the weights)."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"{path}: no such actor file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, empty or not a torch file
        first = (str(exc).splitlines() or [""])[0][:120]
        raise BadInput(f"{path}: not a readable actor file ({type(exc).__name__}{': ' if first else ''}{first})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise BadInput(f"{path}: not an avcbench actor file (expected format {FORMAT!r})")
    try:
        dims = [int(payload["obs_dim"]), *(int(h) for h in payload["hidden"]), int(payload["act_dim"])]
        for k in range(len(dims) - 1):  # before allocating: the declared widths are those of the stored weights
            shape = tuple(payload["state_dict"][f"net.{2 * k}.weight"].shape)
            if shape != (dims[k + 1], dims[k]):
                raise ValueError(f"layer {k} declared {dims[k]} -> {dims[k + 1]}, stored weight {shape}")
        actor = ActorMLP(int(payload["obs_dim"]), int(payload["act_dim"]), tuple(payload["hidden"]),
                         float(payload["obs_scale"]), float(payload["action_scale_v"]))
        actor.load_state_dict(payload["state_dict"])
    except Exception as exc:
        raise BadInput(f"{path}: actor weights do not match their declared shape ({(str(exc).splitlines() or [''])[0][:160]})") from None
    if actor.obs_dim != OBS_DIM or actor.act_dim != N_ACTUATORS:
        raise BadInput(f"{path}: actor maps {actor.obs_dim} -> {actor.act_dim}, expected {OBS_DIM} -> {N_ACTUATORS}")
    observe = payload.get("observe", {"kind": "sensors", "model": None})
    if not isinstance(observe, dict) or observe.get("kind") not in OBSERVE or (
            observe["kind"] != "sensors" and not isinstance(observe.get("model"), str)):
        raise BadInput(f"{path}: unknown observation {observe!r} (expected one of {', '.join(OBSERVE)}, "
                       f"with a design model for 'disturbance')")
    actor.observe, actor.observe_model = observe["kind"], observe.get("model")
    actor.eval()
    meta = {k: v for k, v in payload.items() if k != "state_dict"}
    return actor, meta


def actor_hash(actor: ActorMLP) -> str:
    """sha256 (hex, 16 chars) over the actor's float32 weights in state_dict order and its scales (and
    its observation, when it is not the sensors: the same weights on another input are another actor)."""
    h = hashlib.sha256()
    for k, v in actor.state_dict().items():
        h.update(k.encode())
        h.update(v.detach().to(torch.float32).contiguous().numpy().tobytes())
    h.update(np.array([actor.obs_scale, actor.action_scale_v], dtype=np.float64).tobytes())
    if actor.observe != "sensors":
        h.update(f"observe={actor.observe}:{actor.observe_model}".encode())
    return h.hexdigest()[:16]


class ActorController(Controller):
    """Runs a frozen actor: keeps the 50-sample sensor history (zeros at reset) and maps it to drives.

    An actor that observes the disturbance estimate (``actor.observe == "disturbance"``) is given
    that history instead, built with its own design model's taps and the drives it returned
    (``agents.imc``)."""

    uses_reference = False

    def __init__(self, actor: ActorMLP, name: str = "actor"):
        self.actor = actor.eval()
        self.name = name
        self._hist = np.zeros((1, HISTORY, N_SENSORS))
        self._observer = None
        if actor.observe == "disturbance":
            from plants.registry import design_model_weights

            self._observer = DisturbanceObserver(design_model_weights(actor.observe_model), 1)
        self._last_u = np.zeros((1, N_ACTUATORS))
        self._forward = FrozenForward(actor)   # actor(obs), bit for bit, without its modules' overhead

    def reset(self, batch_size: int) -> None:
        self._hist = np.zeros((batch_size, HISTORY, N_SENSORS))
        self._last_u = np.zeros((batch_size, N_ACTUATORS))
        if self._observer is not None:
            self._observer.reset(batch_size)

    def observation(self) -> np.ndarray:
        """(B, 200) float32 observation in the layout above."""
        if self._observer is not None:
            return self._observer.observation()
        return self._hist.reshape(self._hist.shape[0], OBS_DIM).astype(np.float32)

    def step(self, sensors_v, reference_v=None):
        sensors_v = np.asarray(sensors_v, dtype=np.float64)
        if sensors_v.shape != (self._hist.shape[0], N_SENSORS):
            raise BadInput(f"sensors must have shape ({self._hist.shape[0]}, {N_SENSORS}) (one observation of "
                           f"{OBS_DIM} values per row is built from them), got {tuple(sensors_v.shape)}")
        self._hist[:, 1:] = self._hist[:, :-1]
        self._hist[:, 0] = sensors_v
        if self._observer is not None:
            self._observer.push(sensors_v, self._last_u)   # y(n-1) answered u(n-1)
        u = self._forward(self.observation())
        if self._observer is not None:
            self._last_u = np.clip(u, -DRIVE_LIMIT_V, DRIVE_LIMIT_V)
        return u
