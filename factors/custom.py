"""``SensorFactor``: the gtsam.CustomFactor that factors/ builds, and that knows what it is.

A plain ``gtsam.CustomFactor`` holds only a Python callback: it prints as "CustomFactor on x0",
and neither gtsam's ``serialize()`` nor pickle can store it (the loaded copy raises
``bad_function_call``). Every CustomFactor of factors/ is therefore built as

    SensorFactor(noise_model, keys, kind, args, error_function)

``kind`` names a registered builder and ``args`` are the constructor arguments that rebuild
the factor (``BUILDERS[kind](keys, noise_model, **args)``). They travel inside the callback
gtsam holds (a closure), so they survive ``graph.at(i)``, ``NonlinearFactorGraph(graph)`` copies and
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

# .on is True only while ``spec`` calls one factor's callback, in that thread (thread-local: a
# factor evaluated meanwhile by another thread, e.g. if a binding released the GIL, is unaffected)
_PROBE = threading.local()
_PROBE.on = False


class _Spec(Exception):
    """Raised through gtsam by a probed callback, carrying its kind and arguments."""

    def __init__(self, kind: str, args: dict[str, Any]) -> None:
        super().__init__(kind)
        self.kind = kind
        self.arguments = args  # (Exception.args would turn a dict into a tuple)


def _error_function(kind: str, args: dict[str, Any], fn: Callable) -> Callable:
    """The callable handed to gtsam: ``fn(this, values, H)``, or, while ``spec`` probes it, a
    report of (kind, args). A closure rather than a callable object: one plain Python call."""
    probe = _PROBE

    def error(this, values, H):
        if getattr(probe, "on", False):
            raise _Spec(kind, args)
        return fn(this, values, H)
    return error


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
        super().__init__(noise_model, [int(k) for k in keys], _error_function(kind, args, error_function))

    def __repr__(self) -> str:
        from factors.io import describe
        return describe(self)

    def __reduce__(self):
        """pickle / copy.deepcopy through factors.io (a one-factor graph file in memory)."""
        from factors import io
        g = gtsam.NonlinearFactorGraph()
        g.add(self)
        return io._factor_from_bytes, (io.to_bytes(g),)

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


class ScanPairCore:
    """Shared part of the 2D and 3D scan-to-scan cores: the first scan's field is the map of a
    scan-to-map core ``inner`` (in the first scan's frame), scoring the second scan's points."""

    inner: Any

    def __repr__(self) -> str:
        return repr(self.inner).replace(type(self.inner).__name__, type(self).__name__, 1)

    @property
    def field(self):
        """The first scan's distance field (in its frame)."""
        return self.inner.field

    @property
    def points(self):
        """The second scan's end points (in its frame)."""
        return self.inner.points

    @property
    def dim(self) -> int:
        """Rows of the error: one per used point of the second scan."""
        return self.inner.dim

