"""Reading ground control points, image marks and exposure priors (CSV), and COLMAP database pose priors;
writing CSV tables (marks detected on images, image groups).

CSV files are read as :class:`colmap_rig.csvtable.CsvTable` (a header, columns in any order); every
problem is an InputError naming the file and the line.
"""

from __future__ import annotations

import csv
import logging
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pycolmap

from colmap_rig.csvtable import CsvTable
from colmap_rig.errors import InputError
from colmap_rig.scene.control import ControlPoints, ExposurePriors, Marks

logger = logging.getLogger(__name__)

_XYZ = ("x", "y", "z")
_SXYZ = ("sx", "sy", "sz")
_OPK = ("omega", "phi", "kappa")
_SOPK = ("somega", "sphi", "skappa")


def read_control_points(path: str | Path) -> ControlPoints:
    """Control points CSV: ``point3D_id`` or ``name`` (exactly one of the two columns), then
    ``x,y,z,sx,sy,sz``. σ = 0 fixes an axis, σ > 0 weights it, an empty σ leaves it free (then its
    coordinate may be empty too): planimetric (sz empty) and height-only (sx, sy empty) points are
    fine; a point with no axis given, a negative σ, a non-number, a repeated id or name -> InputError."""
    path = Path(path)
    table = CsvTable(path, "control points", _XYZ + _SXYZ, (), one_of=("point3D_id", "name"))
    by_id = "point3D_id" in table.header
    labels, ids, names, xyz, sigma = [], [], [], [], []
    first: dict[str, int] = {}
    for n, row in table.rows:
        if by_id:
            cell = table.text(n, row, "point3D_id")
            try:
                pid = int(cell)
            except ValueError:
                raise table.fail(n, f"point3D_id {cell!r} is not an integer") from None
            if pid < 0:
                raise table.fail(n, f"point3D_id {pid} is negative")
            if pid >= 2 ** 63:
                raise table.fail(n, f"point3D_id {pid} is out of range (at most 2^63 - 1)")
            label, name = str(pid), None
        else:
            pid, name = -1, table.text(n, row, "name")
            label = name
        if label in first:
            raise table.fail(n, f"point {label!r} already listed on line {first[label]}")
        first[label] = n
        v, s = table.axes(n, row, _XYZ, _SXYZ, zero_sigma=True)
        if all(math.isnan(x) for x in s):
            raise table.fail(n, f"point {label!r} has no axis given (sx, sy and sz all empty)")
        labels.append(label)
        ids.append(pid)
        names.append(name)
        xyz.append(v)
        sigma.append(s)
    control = ControlPoints(label=tuple(labels), point3D_id=np.array(ids, dtype=np.int64), name=tuple(names),
                            xyz=np.array(xyz, dtype=np.float64), sigma=np.array(sigma, dtype=np.float64),
                            source=path)
    logger.info("read %d control points from %s (%d with all three axes)", len(control), path,
                int(control.full.sum()))
    return control


def read_marks(path: str | Path) -> Marks:
    """Image marks CSV: ``image_name,point_name,u,v[,sigma_px]`` (pixels, COLMAP convention: the
    top-left pixel's centre is (0.5, 0.5)); an empty or absent sigma_px is NaN, a given one > 0.
    A repeated (image, point) pair, a non-number or an empty cell -> InputError."""
    path = Path(path)
    table = CsvTable(path, "marks", ("image_name", "point_name", "u", "v"), ("sigma_px",))
    images, points, uv, sig = [], [], [], []
    first: dict[tuple[str, str], int] = {}
    for n, row in table.rows:
        key = (table.text(n, row, "image_name"), table.text(n, row, "point_name"))
        if key in first:
            raise table.fail(n, f"point {key[1]!r} in image {key[0]!r} already marked on line {first[key]}")
        first[key] = n
        u, v = (table.number(n, row, c) for c in ("u", "v"))
        if math.isnan(u) or math.isnan(v):
            raise table.fail(n, f"empty {'u' if math.isnan(u) else 'v'}")
        s = table.number(n, row, "sigma_px") if "sigma_px" in row else math.nan
        if s <= 0:
            raise table.fail(n, f"sigma_px {row['sigma_px']} must be > 0")
        images.append(key[0])
        points.append(key[1])
        uv.append((u, v))
        sig.append(s)
    marks = Marks(image_name=tuple(images), point_name=tuple(points), uv=np.array(uv, dtype=np.float64),
                  sigma_px=np.array(sig, dtype=np.float64), source=path)
    logger.info("read %d marks of %d points from %s", len(marks), len(set(points)), path)
    return marks


def read_exposure_priors(path: str | Path) -> ExposurePriors:
    """Exposure priors CSV: ``image_name,x,y,z,sx,sy,sz[,omega,phi,kappa,somega,sphi,skappa]``
    (antenna positions in the control frame; attitude in degrees; the six attitude columns come
    together). σ > 0; an empty σ means that axis or angle is not observed (its value may be empty).
    A row observing nothing, a repeated image, σ ≤ 0 or a non-number -> InputError."""
    path = Path(path)
    table = CsvTable(path, "exposure priors", ("image_name",) + _XYZ + _SXYZ, _OPK + _SOPK)
    attitude_cols = [c for c in _OPK + _SOPK if c in table.header]
    if attitude_cols and len(attitude_cols) != 6:
        missing = [c for c in _OPK + _SOPK if c not in table.header]
        raise InputError(path, f"line {table.header_line}: attitude columns come as all six of "
                               f"{','.join(_OPK + _SOPK)}; missing {', '.join(missing)}")
    with_attitude = bool(attitude_cols)
    names, xyz, sigma, opk, sopk = [], [], [], [], []
    first: dict[str, int] = {}
    for n, row in table.rows:
        name = table.text(n, row, "image_name")
        if name in first:
            raise table.fail(n, f"image {name!r} already listed on line {first[name]}")
        first[name] = n
        v, s = table.axes(n, row, _XYZ, _SXYZ, zero_sigma=False)
        a, sa = table.axes(n, row, _OPK, _SOPK, zero_sigma=False) if with_attitude else ([], [])
        if all(math.isnan(x) for x in s + sa):
            raise table.fail(n, f"image {name!r} observes nothing (every sigma empty)")
        names.append(name)
        xyz.append(v)
        sigma.append(s)
        opk.append(a)
        sopk.append(sa)
    priors = ExposurePriors(
        image_name=tuple(names), xyz=np.array(xyz, dtype=np.float64), sigma=np.array(sigma, dtype=np.float64),
        attitude_deg=np.array(opk, dtype=np.float64) if with_attitude else None,
        attitude_sigma_deg=np.array(sopk, dtype=np.float64) if with_attitude else None, source=path)
    logger.info("read %d exposure priors from %s%s", len(priors), path, " (with attitude)" if with_attitude else "")
    return priors


def read_database_pose_priors(database: str | Path, image_names_by_id: dict[int, str] | None = None, *,
                              default_sigma: float | None = None) -> ExposurePriors:
    """Position priors of a COLMAP database as ExposurePriors (no attitude).

    A prior of a camera's data belongs to that image; a prior of another sensor's data (an IMU /
    GNSS sensor of a rig) to the image of its frame's reference camera (the frame's lowest image
    id when the rig's reference sensor is not a camera). Names come from ``image_names_by_id``
    (image id -> name, e.g. the model's; priors of other images are dropped with a warning) or
    else from the database. σ per axis is the square root of the covariance diagonal
    (correlations are dropped); priors without a covariance get ``default_sigma``. The database
    is read from a temporary copy (pycolmap writes to a database it opens). CARTESIAN and
    UNDEFINED positions are taken as control-frame coordinates.
    A missing or unreadable database, one without position priors, WGS84 priors, a prior without
    covariance and no ``default_sigma``, or two priors of one image -> InputError naming the file.
    """
    database = Path(database)
    if not database.is_file():
        raise InputError(database, "database does not exist")
    if default_sigma is not None and not default_sigma > 0:
        raise ValueError(f"default_sigma={default_sigma} but expected > 0")
    all_priors, images, frames, rigs = _read_database_copy(database)
    priors = [p for p in all_priors if p.has_position()]
    if not all_priors:
        raise InputError(database, "holds no pose priors")
    if not priors:
        raise InputError(database, f"none of its {len(all_priors)} pose prior(s) has a position")
    if len(priors) < len(all_priors):
        logger.info("%s: %d pose prior(s) without a position ignored", database, len(all_priors) - len(priors))

    def key(data_id) -> tuple[int, int, int]:
        return int(data_id.sensor_id.type.value), int(data_id.sensor_id.id), int(data_id.id)

    camera = int(pycolmap.SensorType.CAMERA.value)
    image_of_data = {key(im.data_id): im.image_id for im in images}
    image_of_data.update(_frame_images(frames, rigs, key, camera))
    names = image_names_by_id if image_names_by_id is not None else {im.image_id: im.name for im in images}

    rows: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    dropped = 0
    for p in priors:
        k = key(p.corr_data_id)
        if p.coordinate_system == pycolmap.PosePriorCoordinateSystem.WGS84:
            raise InputError(database, f"pose prior {p.pose_prior_id} is in WGS84 (latitude, longitude, "
                                       f"altitude); give the priors in a Cartesian frame (e.g. UTM) as a CSV")
        if k not in image_of_data:
            raise InputError(database, f"pose prior {p.pose_prior_id} belongs to sensor data {k} "
                                       f"(type, sensor id, data id) of no image or frame")
        image_id = int(image_of_data[k])
        if image_id not in names:
            dropped += 1
            continue
        name = names[image_id]
        if name in rows:
            raise InputError(database, f"two pose priors for image {name!r}")
        if p.has_position_cov():
            var = np.diag(np.asarray(p.position_covariance, dtype=np.float64))
            if not np.all(var > 0):
                raise InputError(database, f"pose prior {p.pose_prior_id} (image {name!r}) has a position "
                                           f"covariance with diagonal {var.tolist()} (must be > 0)")
            sig = np.sqrt(var)
        elif default_sigma is not None:
            sig = np.full(3, float(default_sigma))
        else:
            raise InputError(database, f"pose prior {p.pose_prior_id} (image {name!r}) has no position "
                                       f"covariance and no default sigma was given")
        rows[name] = (np.asarray(p.position, dtype=np.float64), sig)
    if dropped:
        logger.warning("%s: %d pose prior(s) of images not in the model dropped", database, dropped)
    if not rows:
        raise InputError(database, f"none of its {len(priors)} pose prior(s) belongs to an image of the model")
    out = ExposurePriors(image_name=tuple(rows), xyz=np.array([v[0] for v in rows.values()]),
                         sigma=np.array([v[1] for v in rows.values()]), attitude_deg=None,
                         attitude_sigma_deg=None, source=database)
    logger.info("read %d pose priors from %s", len(out), database)
    return out


def _read_database_copy(database: Path) -> tuple[list, list, list, dict]:
    """Pose priors, images, frames and rigs (by id) of a database, read from a temporary copy:
    opening a database with pycolmap writes to it (schema upgrade, missing tables)."""
    with tempfile.TemporaryDirectory(prefix="colmap-rig-db-") as tmp:
        copy = Path(tmp) / "database.db"
        try:
            shutil.copyfile(database, copy)
        except OSError as exc:
            raise InputError(database, f"cannot read database: {exc.strerror}") from None
        try:
            db = pycolmap.Database.open(str(copy))
        except Exception as exc:  # pycolmap raises RuntimeError / ValueError for non-databases
            raise InputError(database, f"cannot be opened as a COLMAP database: {_one_line(exc)}") from None
        try:
            return (db.read_all_pose_priors(), db.read_all_images(), db.read_all_frames(),
                    {r.rig_id: r for r in db.read_all_rigs()})
        except Exception as exc:
            raise InputError(database, f"cannot be read as a COLMAP database: {_one_line(exc)}") from None
        finally:
            db.close()


def _one_line(exc: BaseException) -> str:
    msg = " ".join(str(exc).split()) or type(exc).__name__
    return msg if len(msg) <= 160 else msg[:157] + "..."


def _frame_images(frames, rigs, key, camera: int) -> dict[tuple[int, int, int], int]:
    """Non-camera data id key -> image id of its frame's reference camera (else lowest image id)."""
    out = {}
    for fr in frames:
        cams = [key(d) for d in fr.data_ids if key(d)[0] == camera]
        others = [key(d) for d in fr.data_ids if key(d)[0] != camera]
        if not cams or not others:
            continue
        rig = rigs.get(fr.rig_id)
        ref = rig.ref_sensor_id if rig is not None else None
        ref_cams = [c for c in cams if ref is not None and int(ref.type.value) == camera and c[1] == ref.id]
        image_id = ref_cams[0][2] if ref_cams else min(c[2] for c in cams)
        out.update({o: image_id for o in others})
    return out


def write_csv(path: Path, rows: list[dict]) -> None:
    """Write dict rows (the same keys, in order) as a CSV with a header line (the format the readers read)."""
    if not rows:
        raise ValueError("no rows to write")
    with Path(path).open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
