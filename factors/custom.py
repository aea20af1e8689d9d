"""``SensorFactor``: the gtsam.CustomFactor that factors/ builds, and that knows what it is.

A plain ``gtsam.CustomFactor`` holds only a Python callback: it prints as "CustomFactor on x0",
and neither gtsam's ``serialize()`` nor pickle can store it (the loaded copy raises
``bad_function_call``). Every CustomFactor of factors/ is therefore built as

    SensorFactor(noise_model, keys, kind, args, error_function)

``kind`` names a registered builder and ``args`` are the constructor arguments that rebuild
the factor (``BUILDERS[kind](keys, noise_model, **args)``). They travel inside the callback
object gtsam holds (``ErrorFunction``), so they survive ``graph.at(i)``, ``graph.clone()`` and
the Python wrapper being garbage collected; ``spec(factor)`` reads them back by calling the
callback once in a probe mode (no Values are touched), ``factors.io`` saves them, and
``repr(factor)`` / ``factors.io.describe(factor)`` print them. The callback holds the numeric
core, never the factor itself, so no reference cycle through C++ keeps either alive.
"""
from __future__ import annotations

import threading
from typing import Any, Callable

import gtsam

Builder = Callable[..., gtsam.NonlinearFactor]

#: kind -> builder(keys, noise_model, **args) returning the gtsam factor (see ``register``)
BUILDERS: dict[str, Builder] = {}

_PROBE = threading.local()


class _Spec(Exception):
    """Raised through gtsam by a probed ErrorFunction, carrying its kind and arguments."""

    def __init__(self, kind: str, args: dict[str, Any]) -> None:
        super().__init__(kind)
        self.kind = kind
        self.arguments = args  # (Exception.args would turn a dict into a tuple)


class ErrorFunction:
    """The callable gtsam calls: ``fn(this, values, H)`` plus the (kind, args) that rebuild it."""

    __slots__ = ("kind", "args", "fn")

    def __init__(self, kind: str, args: dict[str, Any], fn: Callable) -> None:
        self.kind = kind
        self.args = args
        self.fn = fn

    def __call__(self, this, values, H):
        """Evaluate the error (or, in probe mode, report kind and args)."""
        if getattr(_PROBE, "on", False):
            raise _Spec(self.kind, self.args)
        return self.fn(this, values, H)


def register(kind: str, builder: Builder) -> Builder:
    """Register ``builder(keys, noise_model, **args)`` for SensorFactors of ``kind``."""
    if kind in BUILDERS and BUILDERS[kind] is not builder:
        raise ValueError(f"kind: a builder for {kind!r} is already registered")
    BUILDERS[kind] = builder
    return builder


class SensorFactor(gtsam.CustomFactor):
    """A gtsam.CustomFactor built by factors/: same behaviour, plus it prints its kind and
    arguments (``repr``) and factors.io can save and rebuild it."""

    def __init__(self, noise_model: gtsam.noiseModel.Base, keys, kind: str, args: dict[str, Any],
                 error_function: Callable) -> None:
        if kind not in BUILDERS:
            raise ValueError(f"kind: no builder registered for {kind!r}")
        super().__init__(noise_model, [int(k) for k in keys], ErrorFunction(kind, args, error_function))

    def __repr__(self) -> str:
        from factors.io import describe
        return describe(self)

    __str__ = __repr__


def spec(factor) -> tuple[str, dict[str, Any]] | None:
    """(kind, args) of a CustomFactor built by factors/ (also after ``graph.at(i)``), None for
    any other factor. Calls the factor's callback once in probe mode, with empty Values."""
    if not isinstance(factor, gtsam.CustomFactor):
        return None
    _PROBE.on = True
    try:
        factor.unwhitenedError(gtsam.Values())
    except _Spec as s:
        return s.kind, s.arguments
    except Exception:  # a foreign callback failing on empty Values: not ours
        return None
    finally:
        _PROBE.on = False
    return None
