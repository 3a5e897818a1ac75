"""JSON documents the tool writes (reports, truth files): numpy values, paths, NaN as null."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def _default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _finite_or_none(x):
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_or_none(v) for v in x]
    if isinstance(x, np.ndarray):
        return _finite_or_none(x.tolist())
    if isinstance(x, (float, np.floating)) and not math.isfinite(x):
        return None
    return x


def dumps(doc, *, indent: int = 2) -> str:
    """Strict JSON text of ``doc`` (NaN and ±inf written as null)."""
    return json.dumps(_finite_or_none(doc), indent=indent, default=_default, allow_nan=False)


def write_json(path: Path, doc, *, indent: int = 2) -> None:
    """Write ``doc`` to ``path`` as JSON (see :func:`dumps`)."""
    Path(path).write_text(dumps(doc, indent=indent) + "\n")
