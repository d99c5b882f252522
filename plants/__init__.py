"""avcbench plants: the plant family (fir, ode, rig, perturbed), scenarios, identification, envs.

Importing ``plants`` registers the Gymnasium ids ``avcbench/FIR-v0``, ``avcbench/ODE-v0``,
``avcbench/Rig-v0`` and ``avcbench/Perturbed-v0`` (``plants.gym_envs``). Registration is cheap: entry
points are strings, and gymnasium itself is not imported here. If gymnasium is already imported the
ids are registered at once; otherwise a one-shot import hook registers them right after gymnasium is
first imported. ``gymnasium.make("plants:avcbench/FIR-v0")`` also works with no prior import
(gymnasium 1.x has no plugin entry-point group, so there is no packaging hook to declare).
"""
from __future__ import annotations

import sys

GYM_ENTRY_POINT = "plants.gym_envs:VibrationEnv"
#: id -> constructor kwargs of ``plants.gym_envs.VibrationEnv``
GYM_ENVS = {
    "avcbench/FIR-v0": {"plant": "fir"},
    "avcbench/ODE-v0": {"plant": "ode"},
    "avcbench/Rig-v0": {"plant": "rig"},
    "avcbench/Perturbed-v0": {"plant": "perturbed:medium"},
}


def register_gym_envs() -> None:
    """Register the four ids with gymnasium (imports gymnasium; safe to call more than once)."""
    import gymnasium

    for env_id, kwargs in GYM_ENVS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=GYM_ENTRY_POINT, kwargs=dict(kwargs))


class _RegisterAfterGymnasiumImport:
    """A one-shot ``sys.meta_path`` finder: lets the normal finders locate ``gymnasium``, then runs
    ``register_gym_envs`` as soon as the module has finished executing."""

    _busy = False

    def find_spec(self, fullname, path=None, target=None):
        # stay installed until gymnasium really executes: libraries (torchrl) probe it with
        # importlib.util.find_spec first, which must not use the hook up
        if fullname != "gymnasium" or self._busy:
            return None
        from importlib.util import find_spec

        self._busy = True
        try:
            spec = find_spec(fullname)
        finally:
            self._busy = False
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        loader = spec.loader
        exec_module = loader.exec_module

        def exec_then_register(module):
            exec_module(module)
            if self in sys.meta_path:
                sys.meta_path.remove(self)
            register_gym_envs()

        class _Loader:  # delegate everything else to the real loader
            def __getattr__(self, name):
                return getattr(loader, name)

            def create_module(self, spec_):
                return loader.create_module(spec_)

            def exec_module(self, module):
                exec_then_register(module)

        spec.loader = _Loader()
        return spec


if "gymnasium" in sys.modules:
    register_gym_envs()
elif not any(isinstance(f, _RegisterAfterGymnasiumImport) for f in sys.meta_path):
    sys.meta_path.insert(0, _RegisterAfterGymnasiumImport())
