"""User-facing errors: one line naming the file (or option) and the problem."""

from __future__ import annotations

from pathlib import Path


class ColmapRigError(Exception):
    """An error the CLI prints as one line (no traceback)."""


class InputError(ColmapRigError):
    """Bad input: ``InputError(path, problem)`` reads as ``"<path>: <problem>"``."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(problem if path is None else f"{path}: {problem}")


class AdjustmentError(ColmapRigError):
    """The adjustment ended where no model can be written (e.g. a degenerate calibration): exit 3."""
