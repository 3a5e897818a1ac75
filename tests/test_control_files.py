"""Control points, marks and exposure priors CSVs; COLMAP database pose priors."""

import math

import numpy as np
import pycolmap
import pytest

from colmap_rig.errors import InputError
from colmap_rig.io.control_files import (read_control_points, read_database_pose_priors, read_exposure_priors,
                                         read_marks)


def _write(tmp_path, text, name="file.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _one_line_error(reader, path, *fragments):
    with pytest.raises(InputError) as info:
        reader(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg, msg
    for f in fragments:
        assert f in msg, msg
    return msg


# ------------------------------------------------------------------------------------ control points


def test_control_points_by_id_keep_per_axis_sigma(tmp_path):
    path = _write(tmp_path, "point3D_id,x,y,z,sx,sy,sz\n"
                            "# a comment\n"
                            "12, 512345.678901, 5123456.789012, 321.5, 0, 0, 0\n"
                            "\n"
                            "7,512300.1,5123400.2,,0.02,0.02,\n"
                            "3,,,300.25,,,0.05\n"
                            "5,1,2,3,,,\n")
    with pytest.raises(InputError, match=r"line 7: point '5' has no axis given"):
        read_control_points(path)
    path.write_text("\n".join(path.read_text().splitlines()[:-1]) + "\n4,1,2,3,0.1,,\n")
    cp = read_control_points(path)
    assert cp.label == ("12", "7", "3", "4") and cp.name == (None,) * 4 and cp.source == path
    np.testing.assert_array_equal(cp.point3D_id, [12, 7, 3, 4])
    assert cp.point3D_id.dtype == np.int64
    assert cp.xyz[0].tolist() == [512345.678901, 5123456.789012, 321.5]       # full precision
    np.testing.assert_array_equal(cp.sigma[0], [0, 0, 0])                    # fixed
    np.testing.assert_array_equal(cp.sigma[1, :2], [0.02, 0.02])             # weighted planimetric ...
    assert np.isnan(cp.sigma[1, 2]) and np.isnan(cp.xyz[1, 2])               # ... height free
    assert np.isnan(cp.sigma[2, :2]).all() and np.isnan(cp.xyz[2, :2]).all() and cp.sigma[2, 2] == 0.05
    assert cp.sigma[3, 0] == 0.1 and np.isnan(cp.sigma[3, 1:]).all() and cp.xyz[3].tolist() == [1, 2, 3]
    np.testing.assert_array_equal(cp.full, [True, False, False, False])


def test_control_points_by_name_any_column_order(tmp_path):
    path = _write(tmp_path, "sz,name,x,y,z,sx,sy\n0.1,GCP 1,10,20,30,0.1,0.1\n,CP2,1,2,,0,0\n")
    cp = read_control_points(path)
    assert cp.label == ("GCP 1", "CP2") and cp.name == ("GCP 1", "CP2")
    np.testing.assert_array_equal(cp.point3D_id, [-1, -1])
    np.testing.assert_array_equal(cp.xyz[0], [10, 20, 30])
    np.testing.assert_array_equal(cp.sigma[0], [0.1, 0.1, 0.1])


@pytest.mark.parametrize("text, fragments", [
    ("", ["empty control points file"]),
    ("point3D_id,x,y,z,sx,sy,sz\n", ["header but no rows"]),
    ("point3D_id,x,y,z,sx,sy\n1,1,2,3,0,0\n", ["line 1", "missing column(s) sz"]),
    ("x,y,z,sx,sy,sz\n1,2,3,0,0,0\n", ["line 1", "exactly one of the columns point3D_id or name"]),
    ("point3D_id,name,x,y,z,sx,sy,sz\n1,a,1,2,3,0,0,0\n", ["exactly one of the columns"]),
    ("name,x,y,z,sx,sy,sz,colour\na,1,2,3,0,0,0,red\n", ["line 1", "unknown column 'colour'"]),
    ("name,x,y,z,sx,sy,x\n", ["line 1", "a column is named twice"]),
    ("name,x,y,z,sx,sy,sz\na,1,2,3,0,0\n", ["line 2", "6 cells but the header has 7"]),
    ("name,x,y,z,sx,sy,sz\na,1,2,3,0,0,0\nb,1,2,3,-0.1,0,0\n", ["line 3", "sx -0.1 must be >= 0"]),
    ("name,x,y,z,sx,sy,sz\na,1,2,abc,0,0,0\n", ["line 2", "z 'abc' is not a number"]),
    ("name,x,y,z,sx,sy,sz\na,1,2,nan,0,0,0\n", ["line 2", "z 'nan' is not a finite number"]),
    ("name,x,y,z,sx,sy,sz\na,1,2,,0,0,0\n", ["line 2", "sz is given but z is empty"]),
    ("name,x,y,z,sx,sy,sz\na,1,2,3,0,0,0\n\na,4,5,6,0,0,0\n", ["line 4", "point 'a' already listed on line 2"]),
    ("name,x,y,z,sx,sy,sz\n,1,2,3,0,0,0\n", ["line 2", "empty name"]),
    ("point3D_id,x,y,z,sx,sy,sz\n1.5,1,2,3,0,0,0\n", ["line 2", "point3D_id '1.5' is not an integer"]),
    ("point3D_id,x,y,z,sx,sy,sz\n-3,1,2,3,0,0,0\n", ["line 2", "point3D_id -3 is negative"]),
    ("point3D_id,x,y,z,sx,sy,sz\n4,1,2,3,0,0,0\n04,1,2,3,0,0,0\n", ["line 3", "already listed on line 2"]),
    ('name,x,y,z,sx,sy,sz\n"a,1,2,3,0,0,0\n', ["invalid CSV"]),
])
def test_control_points_errors(tmp_path, text, fragments):
    _one_line_error(read_control_points, _write(tmp_path, text), *fragments)


def test_unreadable_files(tmp_path):
    _one_line_error(read_control_points, tmp_path / "missing.csv", "cannot read control points")
    path = tmp_path / "latin1.csv"
    path.write_bytes("name,x,y,z,sx,sy,sz\n\xe9,1,2,3,0,0,0\n".encode("latin-1"))
    _one_line_error(read_marks, path, "not UTF-8")


# ------------------------------------------------------------------------------------------- marks


def test_marks(tmp_path):
    path = _write(tmp_path, "image_name,point_name,u,v,sigma_px\n"
                            "a/0001.jpg,G1,100.5,200.25,0.5\n"
                            "b/0001.jpg,G1,10,20,\n"
                            "a/0001.jpg,G2,1,2,1\n")
    m = read_marks(path)
    assert m.image_name == ("a/0001.jpg", "b/0001.jpg", "a/0001.jpg") and m.point_name == ("G1", "G1", "G2")
    np.testing.assert_array_equal(m.uv, [[100.5, 200.25], [10, 20], [1, 2]])
    assert m.sigma_px[0] == 0.5 and math.isnan(m.sigma_px[1]) and m.sigma_px[2] == 1
    assert m.source == path and len(m) == 3
    m = read_marks(_write(tmp_path, "point_name,image_name,v,u\nG,x.jpg,2,1\n", "no_sigma.csv"))
    np.testing.assert_array_equal(m.uv, [[1, 2]])
    assert np.isnan(m.sigma_px).all()


@pytest.mark.parametrize("text, fragments", [
    ("image_name,point_name,u\na,b,1\n", ["line 1", "missing column(s) v"]),
    ("image_name,point_name,u,v\na,G,1,\n", ["line 2", "empty v"]),
    ("image_name,point_name,u,v\na,G,x,2\n", ["line 2", "u 'x' is not a number"]),
    ("image_name,point_name,u,v,sigma_px\na,G,1,2,0\n", ["line 2", "sigma_px 0 must be > 0"]),
    ("image_name,point_name,u,v\na,G,1,2\nb,G,1,2\na,G,3,4\n", ["line 4", "already marked on line 2"]),
    ("image_name,point_name,u,v\n,G,1,2\n", ["line 2", "empty image_name"]),
])
def test_marks_errors(tmp_path, text, fragments):
    _one_line_error(read_marks, _write(tmp_path, text), *fragments)


# ------------------------------------------------------------------------------------ exposure priors


def test_exposure_priors_position_only(tmp_path):
    path = _write(tmp_path, "image_name,x,y,z,sx,sy,sz\nf/1.jpg,512000.125,5100000.5,250,0.05,0.05,0.1\n"
                            "f/2.jpg,,,251,,,0.2\n")
    p = read_exposure_priors(path)
    assert p.image_name == ("f/1.jpg", "f/2.jpg") and p.attitude_deg is None and p.attitude_sigma_deg is None
    assert p.xyz[0].tolist() == [512000.125, 5100000.5, 250]
    np.testing.assert_array_equal(p.sigma[0], [0.05, 0.05, 0.1])
    assert np.isnan(p.sigma[1, :2]).all() and p.sigma[1, 2] == 0.2


def test_exposure_priors_with_attitude(tmp_path):
    path = _write(tmp_path, "image_name,x,y,z,sx,sy,sz,omega,phi,kappa,somega,sphi,skappa\n"
                            "1.jpg,1,2,3,0.1,0.1,0.1,0.5,-1.5,90,0.01,0.01,0.05\n"
                            "2.jpg,,,,,,,1,2,3,0.02,0.02,\n")
    p = read_exposure_priors(path)
    np.testing.assert_array_equal(p.attitude_deg[0], [0.5, -1.5, 90])
    np.testing.assert_array_equal(p.attitude_sigma_deg[0], [0.01, 0.01, 0.05])
    assert np.isnan(p.xyz[1]).all() and np.isnan(p.sigma[1]).all()
    assert np.isnan(p.attitude_sigma_deg[1, 2]) and p.attitude_deg[1, 2] == 3


@pytest.mark.parametrize("text, fragments", [
    ("image_name,x,y,z,sx,sy,sz,omega,phi,kappa\na,1,2,3,1,1,1,0,0,0\n",
     ["line 1", "missing somega, sphi, skappa"]),
    ("image_name,x,y,z,sx,sy,sz\na,1,2,3,0,1,1\n", ["line 2", "sx 0 must be > 0"]),
    ("image_name,x,y,z,sx,sy,sz\na,1,2,3,1,1,1\na,1,2,3,1,1,1\n", ["line 3", "image 'a' already listed on line 2"]),
    ("image_name,x,y,z,sx,sy,sz\na,1,2,3,,,\n", ["line 2", "image 'a' observes nothing"]),
    ("image_name,x,y,z,sx,sy,sz,omega,phi,kappa,somega,sphi,skappa\na,1,2,3,1,1,1,0,0,,1,1,1\n",
     ["line 2", "skappa is given but kappa is empty"]),
    ("image_name,x,y,z,sx,sy,sz\na,1,2,3,1,1,inf\n", ["line 2", "sz 'inf' is not a finite number"]),
])
def test_exposure_priors_errors(tmp_path, text, fragments):
    _one_line_error(read_exposure_priors, _write(tmp_path, text), *fragments)


# ------------------------------------------------------------------------------------ database priors


def _data(sensor_type, sensor_id, data_id):
    return pycolmap.data_t(sensor_id=pycolmap.sensor_t(type=sensor_type, id=sensor_id), id=data_id)


def _database(path, priors, with_imu_frames=False):
    """Two cameras; images a/1, b/1, a/2, b/2 (ids 1..4). ``priors``: list of (data_t or image id, position,
    covariance or None, coordinate system). With IMU frames: one rig (camera 2 the reference, camera 1 and
    IMU 7 the others) and two frames holding the images and IMU data 100, 101."""
    db = pycolmap.Database.open(str(path))
    for c in (1, 2):
        db.write_camera(pycolmap.Camera.create_from_model_name(c, "PINHOLE", 100.0, 640, 480), use_camera_id=True)
    ids = [db.write_image(pycolmap.Image(name=n, camera_id=c)) for n, c in
           [("a/1.jpg", 1), ("b/1.jpg", 2), ("a/2.jpg", 1), ("b/2.jpg", 2)]]
    if with_imu_frames:
        rig = pycolmap.Rig(rig_id=1)
        rig.add_ref_sensor(pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=2))
        rig.add_sensor(pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=1), pycolmap.Rigid3d())
        rig.add_sensor(pycolmap.sensor_t(type=pycolmap.SensorType.IMU, id=7), pycolmap.Rigid3d())
        db.write_rig(rig, use_rig_id=True)
        for f in range(2):
            frame = pycolmap.Frame(frame_id=f + 1, rig_id=1)
            for i in ids[2 * f:2 * f + 2]:
                frame.add_data_id(db.read_image(i).data_id)
            frame.add_data_id(_data(pycolmap.SensorType.IMU, 7, 100 + f))
            db.write_frame(frame, use_frame_id=True)
    for target, position, cov, system in priors:
        data_id = db.read_image(target).data_id if isinstance(target, int) else target
        kwargs = dict(position=np.asarray(position, dtype=float), corr_data_id=data_id, coordinate_system=system)
        if cov is not None:
            kwargs["position_covariance"] = np.asarray(cov, dtype=float)
        db.write_pose_prior(pycolmap.PosePrior(**kwargs))
    db.close()
    return path


CART = pycolmap.PosePriorCoordinateSystem.CARTESIAN


def test_database_priors_of_images(tmp_path):
    cov = np.array([[0.01, 0.001, 0], [0.001, 0.04, 0], [0, 0, 0.09]])
    path = _database(tmp_path / "db.db", [(1, [512000.5, 5100000.25, 300.0], cov, CART),
                                          (3, [4.0, 5.0, 6.0], np.diag([1.0, 4.0, 9.0]), CART)])
    before = path.read_bytes()
    p = read_database_pose_priors(path)
    assert path.read_bytes() == before                                      # the input is never touched
    assert p.image_name == ("a/1.jpg", "a/2.jpg") and p.source == path and p.attitude_deg is None
    assert p.xyz[0].tolist() == [512000.5, 5100000.25, 300.0]
    np.testing.assert_allclose(p.sigma, [[0.1, 0.2, 0.3], [1.0, 2.0, 3.0]], rtol=1e-15)
    # names from the model: image 3 is not in it, image 1 has another name there
    p = read_database_pose_priors(path, {1: "model/a1.jpg", 2: "b/1.jpg"})
    assert p.image_name == ("model/a1.jpg",)


def test_database_priors_of_frames_go_to_the_reference_camera(tmp_path):
    imu = pycolmap.SensorType.IMU
    path = _database(tmp_path / "db.db", [(_data(imu, 7, 101), [1.0, 2.0, 3.0], None,
                                           pycolmap.PosePriorCoordinateSystem.UNDEFINED),
                                          (_data(imu, 7, 100), [7.0, 8.0, 9.0], np.eye(3) * 0.25, CART)],
                     with_imu_frames=True)
    with pytest.raises(InputError, match=r"db.db: pose prior \d+ \(image 'b/2.jpg'\) has no position covariance"):
        read_database_pose_priors(path)
    p = read_database_pose_priors(path, default_sigma=2.0)
    assert p.image_name == ("b/2.jpg", "b/1.jpg")                          # camera 2 is the rig's reference
    np.testing.assert_array_equal(p.xyz, [[1, 2, 3], [7, 8, 9]])
    np.testing.assert_array_equal(p.sigma, [[2, 2, 2], [0.5, 0.5, 0.5]])


def test_database_prior_errors(tmp_path):
    _one_line_error(read_database_pose_priors, tmp_path / "none.db", "database does not exist")
    assert not (tmp_path / "none.db").exists()
    empty = _database(tmp_path / "empty.db", [])
    _one_line_error(read_database_pose_priors, empty, "holds no pose priors")
    wgs = _database(tmp_path / "wgs.db",
                    [(1, [46.5, 11.3, 500.0], np.eye(3), pycolmap.PosePriorCoordinateSystem.WGS84)])
    _one_line_error(read_database_pose_priors, wgs, "is in WGS84")
    zero = _database(tmp_path / "zero.db", [(2, [1.0, 2.0, 3.0], np.diag([1.0, 0.0, 1.0]), CART)])
    _one_line_error(read_database_pose_priors, zero, "(image 'b/1.jpg') has a position covariance", "must be > 0")
    bad = _write(tmp_path, "not a database", "bad.db")
    _one_line_error(read_database_pose_priors, bad, "cannot be opened as a COLMAP database")
    assert bad.read_text() == "not a database"
    with pytest.raises(InputError, match="none of its 1 pose prior"):
        read_database_pose_priors(zero, {7: "other.jpg"})
