"""A CSV table as colmap-rig's inputs are written: a header line, columns in any order, cells stripped of
spaces, blank lines and lines starting with ``#`` skipped; every problem an InputError naming the file and
the line (file line numbers, counting the header)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from colmap_rig.errors import InputError
from colmap_rig.scene.validate import MAX_COORDINATE


class CsvTable:
    """The records of a CSV file: ``header`` names and ``rows`` [(line, {column: cell})]."""

    def __init__(self, path: Path, what: str, required: tuple[str, ...], optional: tuple[str, ...],
                 one_of: tuple[str, ...] = ()):
        self.path = path
        try:
            text = path.read_text(encoding="utf-8-sig")
        except OSError as exc:
            raise InputError(path, f"cannot read {what}: {exc.strerror}") from None
        except UnicodeDecodeError:
            raise InputError(path, f"the {what} file is not UTF-8 text") from None
        try:
            rows = enumerate(csv.reader(text.splitlines(), strict=True), start=1)
            records = [(n, [c.strip() for c in row]) for n, row in rows
                       if any(c.strip() for c in row) and not row[0].lstrip().startswith("#")]
        except csv.Error as exc:
            raise InputError(path, f"invalid CSV: {exc}") from None
        expected = ",".join(((f"{'|'.join(one_of)}",) if one_of else ()) + required) + \
            (f"[,{','.join(optional)}]" if optional else "")
        if not records:
            raise InputError(path, f"empty {what} file (expected a header {expected})")
        line, header = records[0]
        if len(set(header)) != len(header):
            raise InputError(path, f"line {line}: a column is named twice")
        unknown = [c for c in header if c not in one_of + required + optional]
        if unknown:
            raise InputError(path, f"line {line}: unknown column {unknown[0]!r} (header: {expected})")
        missing = [c for c in required if c not in header]
        if missing:
            raise InputError(path, f"line {line}: missing column(s) {', '.join(missing)} (header: {expected})")
        if one_of and sum(c in header for c in one_of) != 1:
            raise InputError(path, f"line {line}: exactly one of the columns {' or '.join(one_of)} is needed")
        self.header, self.header_line = header, line
        self.rows: list[tuple[int, dict[str, str]]] = []
        for n, cells in records[1:]:
            if len(cells) != len(header):
                raise InputError(path, f"line {n}: {len(cells)} cells but the header has {len(header)}")
            self.rows.append((n, dict(zip(header, cells))))
        if not self.rows:
            raise InputError(path, f"the {what} file has a header but no rows")

    def fail(self, line: int, problem: str) -> InputError:
        return InputError(self.path, f"line {line}: {problem}")

    def text(self, line: int, row: dict[str, str], column: str) -> str:
        if not row[column]:
            raise self.fail(line, f"empty {column}")
        return row[column]

    def number(self, line: int, row: dict[str, str], column: str) -> float:
        """The finite float in ``row[column]``, NaN for an empty cell."""
        cell = row[column]
        if not cell:
            return math.nan
        try:
            value = float(cell)
        except ValueError:
            raise self.fail(line, f"{column} {cell!r} is not a number") from None
        if not math.isfinite(value):
            raise self.fail(line, f"{column} {cell!r} is not a finite number")
        if abs(value) > MAX_COORDINATE:
            raise self.fail(line, f"{column} {cell!r} is beyond {MAX_COORDINATE:g} (no adjustment can use it)")
        return value

    def axes(self, line: int, row: dict[str, str], values: tuple[str, ...], sigmas: tuple[str, ...],
             zero_sigma: bool) -> tuple[list[float], list[float]]:
        """Values and σ's of three axes; empty σ = axis free (value may be empty); σ ≥ 0 (> 0 unless
        ``zero_sigma``); a given σ needs its value."""
        vals, sigs = [], []
        for vc, sc in zip(values, sigmas):
            v, s = self.number(line, row, vc), self.number(line, row, sc)
            if s < 0 or (s == 0 and not zero_sigma):
                raise self.fail(line, f"{sc} {row[sc]} must be {'>= 0' if zero_sigma else '> 0'}")
            if not math.isnan(s) and math.isnan(v):
                raise self.fail(line, f"{sc} is given but {vc} is empty")
            vals.append(v)
            sigs.append(s)
        return vals, sigs


def read_image_groups(path: Path) -> dict[str, str]:
    """{image_name: group} of an image groups CSV (columns image_name,group[,camera_id]; the refined folder's
    ``image_groups.csv`` or a user's ``image_variant.group_file``)."""
    table = CsvTable(Path(path), "image groups", ("image_name", "group"), ("camera_id",))
    return {table.text(n, r, "image_name"): table.text(n, r, "group") for n, r in table.rows}
