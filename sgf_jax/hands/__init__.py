"""Hand models behind one interface (`sgf_jax.hands.base.HandModel`), chosen by name.

Registry: `get_hand_model('procedural')` or `get_hand_model('mano', **kwargs)`. A module that
provides a model registers a builder with `register_hand_model(name, builder)` when imported;
names in `_LAZY_MODULES` are imported on first use, so MANO code loads only when asked for.
"""
import importlib

from sgf_jax.hands.base import HandModel

_BUILDERS = {}
_LAZY_MODULES = {"procedural": "sgf_jax.hands.procedural", "mano": "sgf_jax.hands.mano"}


def register_hand_model(name, builder):
    """Register `builder(**kwargs) -> HandModel` under `name`."""
    _BUILDERS[name] = builder


def get_hand_model(name, **kwargs):
    """-> the HandModel registered as `name` ('procedural', 'mano'), built with kwargs."""
    if name not in _BUILDERS and name in _LAZY_MODULES:
        importlib.import_module(_LAZY_MODULES[name])
    if name not in _BUILDERS:
        known = sorted(set(_BUILDERS) | set(_LAZY_MODULES))
        raise ValueError(f"hand model {name!r} is not registered; known: {known}")
    return _BUILDERS[name](**kwargs)


def _build_procedural(**kwargs):
    if kwargs:
        raise ValueError(f"hand model 'procedural' takes no arguments, got {sorted(kwargs)}")
    from sgf_jax.hands.procedural import procedural_hand
    return procedural_hand()


register_hand_model("procedural", _build_procedural)

__all__ = ["HandModel", "get_hand_model", "register_hand_model"]
