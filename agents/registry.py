"""Controller names (the ``CONTROLLER`` argument) -> controllers.

Built-in names map to ``module:factory`` strings imported on demand; each factory takes a
``DesignContext`` and returns a ``Controller``. Shipped RL policies are actor files under
``agents/policies/NAME.pt``; any other path to an actor file also works. External controllers
register a factory under the entry-point group ``avcbench.controllers``::

    [project.entry-points."avcbench.controllers"]
    my-ctrl = "my_package.my_module:MyController"
"""
from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from pathlib import Path
from typing import Callable

from agents.base import Controller, DesignContext
from plants.errors import BadInput

POLICY_DIR = Path(__file__).resolve().parent / "policies"
ENTRY_POINT_GROUP = "avcbench.controllers"

BUILTIN: dict[str, str] = {
    "none": "agents.base:NoControl",
    "fxlms": "agents.fxlms:FxLMS",
    "fxlms-fb": "agents.fxlms_fb:FeedbackFxLMS",
    "fxlms-id": "agents.fxlms_id:IdentifiedFxLMS",
    "lqr": "agents.lqr:LQR",
    "lqg": "agents.lqr:LQG",
    "bound": "agents.bound:Bound",
}
POLICIES = ("ddpg", "td3", "sac", "ppo", "ddpg-dr", "td3-dr", "reinforce", "reinforce-bb")

_EXTRA: dict[str, Callable[[DesignContext], Controller]] = {}


def register(name: str, factory: Callable[[DesignContext], Controller]) -> None:
    """Register a controller factory in-process (tests, notebooks)."""
    _EXTRA[name] = factory


def _external() -> dict:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def controller_names() -> list[str]:
    """Every name that ``make_controller`` accepts (besides checkpoint paths)."""
    return list(BUILTIN) + list(POLICIES) + sorted(set(_external()) | set(_EXTRA))


def _load_factory(target: str):
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            raise BadInput(f"controller module {module_name} is not available in this version") from None
        raise
    return getattr(module, attr)


def policy_path(name: str) -> Path:
    """The shipped actor file of a policy name (may not exist)."""
    return POLICY_DIR / f"{name}.pt"


def make_controller(name: str, ctx: DesignContext | None = None) -> Controller:
    """Build controller ``name`` for ``ctx``. Unknown names raise ``BadInput`` listing what exists."""
    ctx = ctx or DesignContext()
    if name in _EXTRA:
        return _EXTRA[name](ctx)
    if name in BUILTIN:
        return _load_factory(BUILTIN[name])(ctx)
    if name in POLICIES:
        from agents.mlp import ActorController, load_actor

        path = policy_path(name)
        if not path.is_file():
            raise BadInput(f"no shipped policy {name!r} ({path} is missing; train one with `avcbench train`)")
        actor, _ = load_actor(path)
        return ActorController(actor, name=name)
    ext = _external()
    if name in ext:
        return ext[name].load()(ctx)
    if name.endswith(".pt") or Path(name).is_file():
        from agents.mlp import ActorController, load_actor

        actor, meta = load_actor(name)
        return ActorController(actor, name=meta.get("agent", "actor"))
    raise BadInput(f"unknown controller {name!r}; accepted: {', '.join(controller_names())}, or a path to an actor file")
