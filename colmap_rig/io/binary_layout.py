"""Size check of COLMAP binary model files before pycolmap reads them.

COLMAP's binary files are a little-endian ``uint64`` record count followed by the records;
pycolmap reads them without checking the file's end, so a truncated file is read on with
zeros and a random one declares counts that make it allocate many GB. This module walks the
record *sizes* only (counts, the model's parameter count, name terminators, track and
points2D lengths), bounded by the file size, and refuses a file whose declared counts do not
fit its bytes exactly. It is not a reader: pycolmap reads the values afterwards.

Layout (COLMAP ≥ 3.12, ``reconstruction_io_binary.cc``), sizes in bytes:

- cameras: ``camera_id u32, model_id i32, width u64, height u64, params f64 × n(model)``
- images: ``image_id u32, qvec f64×4, tvec f64×3, camera_id u32, name NUL-terminated,
  num_points2D u64, (x f64, y f64, point3D_id u64) × num_points2D``
- points3D: ``point3D_id u64, xyz f64×3, rgb u8×3, error f64, track_length u64,
  (image_id u32, point2D_idx u32) × track_length``
- rigs: ``rig_id u32, num_sensors u32, [ref type i32, id u32], (type i32, id u32, has_pose u8,
  [qvec f64×4, tvec f64×3]) × (num_sensors − 1)``
- frames: ``frame_id u32, rig_id u32, qvec f64×4, tvec f64×3, num_data_ids u32,
  (type i32, sensor_id u32, data_id u64) × num_data_ids``
"""

from __future__ import annotations

import mmap
import struct
from collections.abc import Callable
from functools import cache
from pathlib import Path

from colmap_rig.errors import InputError

_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_I32 = struct.Struct("<i")
_U8 = struct.Struct("<B")

_MIN_RECORD = {"cameras": 24, "images": 73, "points3D": 51, "rigs": 8, "frames": 68}
_WHAT = {"cameras": "cameras", "images": "images", "points3D": "3D points", "rigs": "rigs", "frames": "frames"}


@cache
def camera_model_num_params() -> dict[int, int]:
    """COLMAP camera model id -> number of parameters (from pycolmap)."""
    import pycolmap

    out = {}
    for name, model in pycolmap.CameraModelId.__members__.items():
        if name != "INVALID":
            out[int(model.value)] = len(pycolmap.Camera.create_from_model_name(0, name, 1.0, 1, 1).params)
    return out


class _Walk:
    """A read position in a file's bytes; every step is checked against the file size."""

    def __init__(self, path: Path, buf, name: str):
        self.path, self.buf, self.size, self.name, self.pos = path, buf, len(buf), name, 0

    def fail(self, problem: str) -> InputError:
        return InputError(self.path, problem)

    def skip(self, n: int, what: str) -> None:
        if self.pos + n > self.size:
            raise self.fail(f"truncated: {what} needs bytes {self.pos}–{self.pos + n} but the file ends at "
                            f"{self.size}")
        self.pos += n

    def read(self, fmt: struct.Struct, what: str) -> int:
        start = self.pos
        self.skip(fmt.size, what)
        return fmt.unpack_from(self.buf, start)[0]

    def count(self, n: int, item_size: int, where: str, items: str) -> None:
        """``n`` items of at least ``item_size`` bytes each must fit in what is left of the file."""
        left = self.size - self.pos
        if n * item_size > left:
            raise self.fail(f"{where} declares {n} {items} of {item_size}+ bytes each but only {left} bytes "
                            f"follow (truncated, or not a COLMAP {self.name}.bin)")


def _cameras(w: _Walk, n: int) -> None:
    params = camera_model_num_params()
    for k in range(n):
        start = w.pos
        w.skip(4, f"camera record {k}")
        model_id = w.read(_I32, f"camera record {k}")
        num = params.get(model_id)
        if num is None:
            raise w.fail(f"camera record {k} (byte {start}): unknown camera model id {model_id}")
        w.skip(16 + 8 * num, f"camera record {k} ({num} parameters)")


def _images(w: _Walk, n: int) -> None:
    buf, size, pos = w.buf, w.size, w.pos
    find, unpack = buf.find, _U64.unpack_from
    for k in range(n):
        name = pos + 64
        end = find(b"\0", name) if name <= size else -1
        if end < 0:
            raise w.fail(f"truncated: image record {k} (from byte {pos}) ends before its name's terminating NUL")
        try:
            bytes(buf[name:end]).decode("utf-8")
        except UnicodeDecodeError:
            raise w.fail(f"image record {k} (byte {name}): the image name is not UTF-8 text") from None
        w.pos = end + 1
        num = w.read(_U64, f"image record {k}") if end + 9 > size else unpack(buf, end + 1)[0]
        pos = end + 9 + 24 * num
        if pos > size:
            w.pos = end + 9
            w.count(num, 24, f"image record {k}", "points2D")
    w.pos = pos


def _points3D(w: _Walk, n: int) -> None:
    buf, size, pos = w.buf, w.size, w.pos
    unpack = _U64.unpack_from
    for k in range(n):
        head = pos + 51
        if head > size:
            w.pos = pos
            w.skip(51, f"3D point record {k}")
        num = unpack(buf, head - 8)[0]
        pos = head + 8 * num
        if pos > size:
            w.pos = head
            w.count(num, 8, f"3D point record {k}", "track elements")
    w.pos = pos


def _rigs(w: _Walk, n: int) -> None:
    for k in range(n):
        w.skip(4, f"rig record {k}")
        num = w.read(_U32, f"rig record {k}")
        if num == 0:
            continue
        w.skip(8, f"rig record {k}'s reference sensor")
        w.count(num - 1, 9, f"rig record {k}", "non-reference sensors")
        for j in range(num - 1):
            w.skip(8, f"rig record {k} sensor {j + 1}")
            if w.read(_U8, f"rig record {k} sensor {j + 1}"):
                w.skip(56, f"rig record {k} sensor {j + 1}'s sensor_from_rig")


def _frames(w: _Walk, n: int) -> None:
    for k in range(n):
        w.skip(64, f"frame record {k}")
        num = w.read(_U32, f"frame record {k}")
        w.count(num, 16, f"frame record {k}", "data ids")
        w.pos += 16 * num


_RECORDS: dict[str, Callable[[_Walk, int], None]] = {
    "cameras": _cameras, "images": _images, "points3D": _points3D, "rigs": _rigs, "frames": _frames}


def check_binary_file(path: Path, name: str) -> int:
    """Walk the record sizes of COLMAP binary file ``path`` (``name`` one of cameras, images,
    points3D, rigs, frames); return its record count. InputError naming the file and the record
    when the declared counts do not fit the file's bytes exactly."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            size = path.stat().st_size
            if size < 8:
                raise InputError(path, f"truncated: {size} bytes, shorter than the 8-byte count every COLMAP "
                                       f"binary file starts with")
            with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as buf:
                w = _Walk(path, buf, name)
                n = w.read(_U64, "the record count")
                w.count(n, _MIN_RECORD[name], "the header", f"{_WHAT[name]} records")
                _RECORDS[name](w, n)
                if w.pos != w.size:
                    raise w.fail(f"{w.size - w.pos} bytes after the last of its {n} {_WHAT[name]} records "
                                 f"(ends at byte {w.pos} of {w.size}): corrupt, or not a COLMAP {name}.bin")
                return n
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror or exc}") from None


def check_binary_model(folder: Path, names: tuple[str, ...]) -> None:
    """:func:`check_binary_file` on ``folder/<name>.bin`` for each of ``names`` that exists."""
    for name in names:
        path = Path(folder) / f"{name}.bin"
        if path.is_file():
            check_binary_file(path, name)
