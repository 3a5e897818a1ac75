"""Line check of COLMAP text model files before pycolmap reads them.

pycolmap's text reader fails without a line number, sometimes blames the wrong file (a bad
``images.txt`` line surfaces as an error in ``points3D.txt``) and accepts some broken lines (an
odd token count in a track). This module checks each data line's token count and token types
(COLMAP's ``reconstruction_io_text.cc`` layout; ``#`` comments and blank lines skipped, the second
line of an image is its points2D list even when empty) and refuses the first bad line by file and
line number. It is not a reader: pycolmap reads the values afterwards.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from colmap_rig.errors import InputError
from colmap_rig.io.binary_layout import camera_model_num_params

_SENSOR_TYPES = ("CAMERA", "IMU")


class _BadLine(Exception):
    pass


def _int(token: str, what: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise _BadLine(f"{what} {token!r} is not an integer") from None


def _float(token: str, what: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise _BadLine(f"{what} {token!r} is not a number") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise _BadLine(f"{what} {token!r} is not a finite number")
    return value


def _floats(tokens: list[str], what: str) -> None:
    for t in tokens:
        _float(t, what)


def _count(tokens: list[str], n: int, what: str, exact: bool = True) -> None:
    if len(tokens) < n or (exact and len(tokens) != n):
        raise _BadLine(f"{len(tokens)} values, expected {'' if exact else 'at least '}{n} ({what})")


def _sensor(tokens: list[str], k: int) -> None:
    if tokens[k] not in _SENSOR_TYPES:
        raise _BadLine(f"sensor type {tokens[k]!r} is not one of {', '.join(_SENSOR_TYPES)}")
    _int(tokens[k + 1], "sensor id")


def _camera(tokens: list[str]) -> None:
    import pycolmap

    _count(tokens, 4, "CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]", exact=False)
    _int(tokens[0], "CAMERA_ID")
    model = pycolmap.CameraModelId.__members__.get(tokens[1])
    n = None if model is None else camera_model_num_params().get(int(model.value))
    if n is None:
        raise _BadLine(f"unknown camera model {tokens[1]!r}")
    _int(tokens[2], "WIDTH")
    _int(tokens[3], "HEIGHT")
    _count(tokens, 4 + n, f"{tokens[1]} has {n} parameters")
    _floats(tokens[4:], "parameter")


def _image(tokens: list[str]) -> None:
    _count(tokens, 10, "IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", exact=False)
    _int(tokens[0], "IMAGE_ID")
    _floats(tokens[1:8], "pose value")
    _int(tokens[8], "CAMERA_ID")


def _all_parse(tokens: list[str], dtype) -> bool:
    """All ``tokens`` parse as ``dtype`` (float: and are finite) — numpy's fast path of the checks."""
    try:
        values = np.array(tokens, dtype=dtype)
    except (ValueError, OverflowError):
        return False
    return dtype is not float or bool(np.isfinite(values).all())


def _points2D(tokens: list[str]) -> None:
    if len(tokens) % 3:
        raise _BadLine(f"{len(tokens)} values in the points2D line, not a multiple of 3 (X Y POINT3D_ID)")
    xy = [t for k, t in enumerate(tokens) if k % 3 != 2]
    if _all_parse(xy, float) and _all_parse(tokens[2::3], np.int64):
        return
    for k in range(0, len(tokens), 3):
        _float(tokens[k], "X")
        _float(tokens[k + 1], "Y")
        _int(tokens[k + 2], "POINT3D_ID")


def _point3D(tokens: list[str]) -> None:
    _count(tokens, 8, "POINT3D_ID X Y Z R G B ERROR TRACK[]", exact=False)
    _int(tokens[0], "POINT3D_ID")
    _floats(tokens[1:4], "coordinate")
    for t in tokens[4:7]:
        if not 0 <= _int(t, "colour") <= 255:
            raise _BadLine(f"colour {t} is not in 0..255")
    _float(tokens[7], "ERROR")
    if (len(tokens) - 8) % 2:
        raise _BadLine(f"{len(tokens) - 8} track values, not pairs of IMAGE_ID POINT2D_IDX")
    if _all_parse(tokens[8:], np.int64):
        return
    for t in tokens[8:]:
        _int(t, "track entry")


def _rig(tokens: list[str]) -> None:
    _count(tokens, 2, "RIG_ID NUM_SENSORS ...", exact=False)
    _int(tokens[0], "RIG_ID")
    n = _int(tokens[1], "NUM_SENSORS")
    if n < 0:
        raise _BadLine(f"NUM_SENSORS {n} is negative")
    k = 2
    if n > 0:
        _count(tokens, k + 2, "the reference sensor's TYPE ID", exact=False)
        _sensor(tokens, k)
        k += 2
    for j in range(n - 1):
        _count(tokens, k + 3, f"sensor {j + 1}: TYPE ID HAS_POSE", exact=False)
        _sensor(tokens, k)
        has_pose = _int(tokens[k + 2], "HAS_POSE")
        k += 3
        if has_pose:
            _count(tokens, k + 7, f"sensor {j + 1}: QW QX QY QZ TX TY TZ", exact=False)
            _floats(tokens[k:k + 7], "sensor_from_rig value")
            k += 7
    _count(tokens, k, f"{n} sensors")


def _frame(tokens: list[str]) -> None:
    _count(tokens, 10, "FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS ...", exact=False)
    _int(tokens[0], "FRAME_ID")
    _int(tokens[1], "RIG_ID")
    _floats(tokens[2:9], "rig_from_world value")
    n = _int(tokens[9], "NUM_DATA_IDS")
    _count(tokens, 10 + 3 * n, f"{n} data ids of SENSOR_TYPE SENSOR_ID DATA_ID")
    for k in range(10, len(tokens), 3):
        _sensor(tokens, k)
        _int(tokens[k + 2], "DATA_ID")


def _data_lines(lines: list[str]) -> Iterator[tuple[int, list[str]]]:
    """(line number, tokens) of the records; an image's points2D line follows its first line."""
    for n, line in enumerate(lines, start=1):
        text = line.strip()
        if text and not text.startswith("#"):
            yield n, text.split()


_CHECK: dict[str, Callable[[list[str]], None]] = {
    "cameras": _camera, "points3D": _point3D, "rigs": _rig, "frames": _frame}


def check_text_file(path: Path, name: str) -> None:
    """Check the data lines of COLMAP text file ``path`` (``name`` one of cameras, images,
    points3D, rigs, frames); InputError naming the file and the first bad line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        line = text_line_of(path, exc.start)
        raise InputError(path, f"line {line}: not UTF-8 text") from None
    lines = text.split("\n")
    n = 0
    try:
        if name == "images":
            k = 0
            while k < len(lines):
                n, text = k + 1, lines[k].strip()
                k += 1
                if not text or text.startswith("#"):
                    continue
                _image(text.split())
                n = k + 1
                if k >= len(lines):
                    raise _BadLine("the image's points2D line is missing (end of file)")
                _points2D(lines[k].split())
                k += 1
        else:
            check = _CHECK[name]
            for n, tokens in _data_lines(lines):
                check(tokens)
    except _BadLine as bad:
        raise InputError(path, f"line {n}: {bad}") from None


def text_line_of(path: Path, offset: int) -> int:
    """1-based line number of byte ``offset`` in ``path``."""
    with open(path, "rb") as fh:
        return fh.read(offset).count(b"\n") + 1


def check_text_model(folder: Path, names: tuple[str, ...]) -> None:
    """:func:`check_text_file` on ``folder/<name>.txt`` for each of ``names`` that exists."""
    for name in names:
        path = Path(folder) / f"{name}.txt"
        if path.is_file():
            check_text_file(path, name)
