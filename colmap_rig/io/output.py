"""Atomic output folders: write into a temporary sibling, rename into place when complete."""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from colmap_rig.errors import InputError

logger = logging.getLogger(__name__)


def _check_not_input(out_dir: Path, inputs: Sequence[Path]) -> None:
    """Refuse an out_dir that is, contains or lies inside one of the inputs."""
    for inp in inputs:
        inp = Path(inp).resolve()
        if out_dir == inp:
            raise InputError(out_dir, "output folder is an input; choose a new folder")
        if out_dir in inp.parents:
            raise InputError(out_dir, f"output folder contains the input {inp}; choose a new folder")
        if inp in out_dir.parents:
            raise InputError(out_dir, f"output folder is inside the input {inp}; choose a new folder")


def check_output_folder(out_dir: Path, *, overwrite: bool, inputs: Sequence[Path] = ()) -> Path:
    """Refuse ``out_dir`` now (before any work) where :func:`output_folder` would refuse it later;
    returns it resolved."""
    out_dir = Path(out_dir).resolve()
    _check_not_input(out_dir, inputs)
    if out_dir.exists():
        if not out_dir.is_dir():
            raise InputError(out_dir, "output path exists and is not a folder")
        if any(out_dir.iterdir()) and not overwrite:
            raise InputError(out_dir, "output folder exists and is not empty; use --overwrite to replace it")
    return out_dir


@contextmanager
def output_folder(out_dir: Path, *, overwrite: bool, inputs: Sequence[Path] = ()) -> Iterator[Path]:
    """Yield a temporary sibling folder of ``out_dir``; on success it becomes ``out_dir``.

    A non-empty existing ``out_dir`` is refused unless ``overwrite`` (then it is replaced only
    after the new folder is complete). On an exception the temporary folder is removed and
    ``out_dir`` is left as it was. ``inputs`` (files or folders) are never written to.
    """
    out_dir = check_output_folder(out_dir, overwrite=overwrite, inputs=inputs)
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    except OSError as exc:    # a file in the way, a read-only or full file system, no permission
        in_the_way = next((p for p in out_dir.parents if p.exists() and not p.is_dir()), None)
        problem = f"{in_the_way} is a file, not a folder" if in_the_way else \
            f"{exc.strerror or exc} in {out_dir.parent}"
        raise InputError(out_dir, f"cannot create the output folder: {problem}") from None
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _move_into_place(tmp, out_dir)
    logger.info("wrote %s", out_dir)


def _move_into_place(tmp: Path, out_dir: Path) -> None:
    """Rename ``tmp`` to ``out_dir``, replacing an existing ``out_dir`` only once ``tmp`` is in place."""
    if not out_dir.exists():
        os.rename(tmp, out_dir)
        return
    backup = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
    backup.rmdir()
    os.rename(out_dir, backup)
    try:
        os.rename(tmp, out_dir)
    except BaseException:
        os.rename(backup, out_dir)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(backup)
