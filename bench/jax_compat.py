"""Lets flax 0.12.8 import on the GPU machine's jax 0.11.2.

flax 0.12.8 (the newest release) defines its optional HiJAX variables at import time against
jax 0.10's `jax.experimental.hijax` names, some of which jax 0.11 removed. That code path is off
by default (flax_hijax_variable=False) and never runs here; standing in inert classes for the
missing names only lets flax's module-level definitions succeed. A no-op on jax 0.10.
"""
import jax.experimental.hijax as _hijax


class _Unavailable:
    """Stands in for a removed hijax class; constructible, never used."""

    def __init__(self, *args, **kwargs):
        del args, kwargs


for _name in ("HiPrimitive", "AvalQDD", "AvalMutableQDD", "MutableHiType"):
    if not hasattr(_hijax, _name):
        setattr(_hijax, _name, type(_name, (_Unavailable,), {}))
