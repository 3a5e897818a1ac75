"""Frame map CSV: one row per image, ``image_name,sensor,frame[,rig]`` with a header line."""

from __future__ import annotations

import csv
import logging
from pathlib import Path

from colmap_rig.errors import InputError
from colmap_rig.scene.sources import FrameMapRow

logger = logging.getLogger(__name__)

_REQUIRED = ("image_name", "sensor", "frame")
_OPTIONAL = ("rig",)


def read_frame_map(path: str | Path) -> list[FrameMapRow]:
    """Read a frame map CSV. Columns may come in any order; cells are stripped of spaces; blank
    lines are skipped. Missing or unknown columns, empty cells, wrong cell counts and an image
    listed twice are InputErrors naming the file and line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(path, f"cannot read frame map: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(path, "the frame map is not UTF-8 text") from None
    try:
        records = [(n, [cell.strip() for cell in row]) for n, row in
                   enumerate(csv.reader(text.splitlines()), start=1) if any(cell.strip() for cell in row)]
    except csv.Error as exc:
        raise InputError(path, f"invalid CSV: {exc}") from None
    if not records:
        raise InputError(path, "empty frame map (expected a header image_name,sensor,frame[,rig])")
    header_line, header = records[0]
    missing = [c for c in _REQUIRED if c not in header]
    if missing:
        raise InputError(path, f"line {header_line}: missing column(s) {', '.join(missing)} "
                               f"(header must name image_name,sensor,frame[,rig])")
    unknown = [c for c in header if c not in _REQUIRED + _OPTIONAL]
    if unknown:
        raise InputError(path, f"line {header_line}: unknown column {unknown[0]!r} "
                               f"(allowed: {', '.join(_REQUIRED + _OPTIONAL)})")
    if len(set(header)) != len(header):
        raise InputError(path, f"line {header_line}: a column is named twice")
    col = {name: header.index(name) for name in header}

    rows: list[FrameMapRow] = []
    first_line: dict[str, int] = {}
    for n, cells in records[1:]:
        if len(cells) != len(header):
            raise InputError(path, f"line {n}: {len(cells)} cells but the header has {len(header)}")
        empty = [name for name, k in col.items() if not cells[k]]
        if empty:
            raise InputError(path, f"line {n}: empty {empty[0]}")
        name = cells[col["image_name"]]
        if name in first_line:
            raise InputError(path, f"line {n}: image {name!r} already listed on line {first_line[name]}")
        first_line[name] = n
        rows.append(FrameMapRow(line=n, image_name=name, sensor=cells[col["sensor"]],
                                frame=cells[col["frame"]], rig=cells[col["rig"]] if "rig" in col else None))
    if not rows:
        raise InputError(path, "the frame map lists no images")
    logger.debug("read %d rows from %s", len(rows), path)
    return rows
