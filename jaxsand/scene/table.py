"""Validated reading of one table of a scene: typed getters that name the key in every error."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

AXES = "xyz"
REQUIRED = object()


class SceneError(ValueError):
    """A scene file or dict is malformed; the message names the key and what it allows."""


def shaped_tables(raw: list, name: str, shapes: dict[str, tuple[str, ...]], common=()):
    """The entries of the array of tables [[name]] (``raw``, a non-empty list), each checked to
    be a table whose ``shape`` is a key of ``shapes``: a list of (label, shape, Table) with the
    keys "shape", ``common`` and those of its shape allowed."""
    if not isinstance(raw, list):
        raise SceneError(f"[[{name}]] must be an array of tables: write [[{name}]] once each")
    out = []
    for i, entry in enumerate(raw, start=1):
        label = f"[[{name}]] {i}"
        if not isinstance(entry, dict):
            raise SceneError(f"{label} must be a table, got {entry!r}")
        shape = entry.get("shape")
        if shape not in shapes:
            raise SceneError(
                f"{label} shape must be one of {', '.join(repr(s) for s in shapes)}, got {shape!r}"
            )
        out.append(
            (label, shape, Table(f"{label} ({shape})", entry, (*common, "shape", *shapes[shape])))
        )
    return out


class Table:
    """One table of the scene with typed, validated getters; unknown keys are rejected."""

    def __init__(self, label: str, data: Any, allowed: tuple[str, ...]):
        if not isinstance(data, dict):
            raise SceneError(f"{label} must be a table, got {data!r}")
        unknown = [k for k in data if k not in allowed]
        if unknown:
            raise SceneError(
                f"{label} has unknown key {unknown[0]!r}; allowed keys: {', '.join(allowed)}"
            )
        self.label, self.data = label, data

    def raw(self, key: str, default):
        """The value of ``key`` as given, or ``default`` (a missing required key is an error)."""
        if key in self.data:
            return self.data[key]
        if default is REQUIRED:
            raise SceneError(f"{self.label} {key} is required")
        return default

    def fail(self, key: str, what: str) -> SceneError:
        return SceneError(f"{self.label} {key} {what}")

    def number(self, key: str, default=REQUIRED, *, positive=False, nonnegative=False):
        value = self.raw(key, default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, f"must be a number, got {value!r}")
        if not math.isfinite(value):
            raise self.fail(key, f"must be finite, got {value!r}")
        if positive and value <= 0:
            raise self.fail(key, f"must be > 0, got {value!r}")
        if nonnegative and value < 0:
            raise self.fail(key, f"must be >= 0, got {value!r}")
        return float(value)

    def integer(self, key: str, default=REQUIRED, *, positive=False):
        value = self.raw(key, default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"must be an integer, got {value!r}")
        if positive and value <= 0:
            raise self.fail(key, f"must be > 0, got {value!r}")
        return value

    def vector(self, key: str, dim: int, default=REQUIRED) -> np.ndarray:
        value = self.raw(key, default)
        ok = isinstance(value, (list, tuple)) and len(value) == dim
        ok = ok and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in value)
        if not ok:
            raise self.fail(key, f"must be a list of {dim} numbers (one per axis), got {value!r}")
        out = np.asarray(value, dtype=np.float64)
        if not np.all(np.isfinite(out)):
            raise self.fail(key, f"must be finite, got {value!r}")
        return out

    def boolean(self, key: str, default=REQUIRED) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise self.fail(key, f"must be true or false, got {value!r}")
        return value

    def choice(self, key: str, allowed: tuple[str, ...], default=REQUIRED) -> str:
        value = self.raw(key, default)
        if value not in allowed:
            raise self.fail(
                key, f"must be one of {', '.join(repr(a) for a in allowed)}, got {value!r}"
            )
        return value


def check_box(label: str, lower, upper) -> None:
    """Raise SceneError unless lower < upper on every axis of the box named ``label``."""
    for a, (lo, hi) in enumerate(zip(lower, upper, strict=True)):
        if lo >= hi:
            raise SceneError(
                f"{label} lower must be < upper on every axis; on {AXES[a]}: "
                f"lower {lo:g} >= upper {hi:g}"
            )
