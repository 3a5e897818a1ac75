"""A camera's intrinsic model as the adjustment sees it: residual and Jacobians per observation.

Two kinds (conventions in ``docs/camera_models.md``):

- :class:`ColmapCalibration` — a COLMAP model (``camera.models.get_model``), pixel residuals.
- :class:`PhotogrammetricCalibration` — the Brown model of DBAT (paper 001) with principal
  distance and principal point in millimetres, in the *photogrammetric* (backward: the
  measured point is corrected, Fig. 2) or the *computer-vision* (forward: the ideal point is
  distorted, Fig. 3) formulation, with the affinity b1/b2 none, before or after the
  distortion (models 2, 3, 4 of eq. 10).

:func:`admissible` checks a refine set (group or parameter names) against a calibration.
"""

from __future__ import annotations

import abc
import logging
import re
from collections.abc import Sequence

import numpy as np

from colmap_rig.camera.chain import Chain, Step
from colmap_rig.camera.distortion import Displace, RadialTerm, TangentialTerm
from colmap_rig.camera.models import get_model
from colmap_rig.camera.modules import (FocalScaling, PinholeProjection, PrincipalPoint,
                                       check_params, check_points)
from colmap_rig.camera.sensor_modules import (Affinity, PixelToSensor, SensorToPixel,
                                              SubtractPrincipalPoint)

logger = logging.getLogger(__name__)

FORMULATIONS = ("photogrammetric", "computer_vision")
AFFINITIES = ("none", "before_distortion", "after_distortion")


class Calibration(abc.ABC):
    """A camera's intrinsic model as the adjustment sees it.

    ``param_names``/``param_units`` give the order and units of the parameter vector,
    ``groups`` maps refine/prior group names (and every parameter name) to parameter indices.
    """

    name: str
    param_names: tuple[str, ...]
    param_units: tuple[str, ...]
    groups: dict[str, tuple[int, ...]]
    width: int
    height: int

    @property
    def num_params(self) -> int:
        return len(self.param_names)

    def _check(self, points_in_cam, params, observed_px=None):
        X = check_points(points_in_cam, 3, "points_in_cam")
        p = check_params(params, len(X), self.num_params)
        if observed_px is None:
            return X, p
        uv = check_points(observed_px, 2, "observed_px")
        if len(uv) != len(X):
            raise ValueError(f"observed_px.shape={uv.shape} but expected ({len(X)},2)")
        return X, p, uv

    @abc.abstractmethod
    def residual(self, points_in_cam: np.ndarray, observed_px: np.ndarray, params: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points_in_cam (N,3), observed_px (N,2), params (P,) or (N,P) -> r (N,2) predicted −
        observed in px, J_point (N,2,3) = ∂r/∂points_in_cam, J_params (N,2,P) = ∂r/∂params."""

    @abc.abstractmethod
    def project(self, points_in_cam: np.ndarray, params: np.ndarray) -> np.ndarray:
        """(N,3), (P,) or (N,P) -> (N,2) the pixel this camera measures for each point
        (backward models: by inverting the correction, so residual(X, project(X)) ≈ 0)."""

    @abc.abstractmethod
    def unproject(self, pixels: np.ndarray, params: np.ndarray) -> np.ndarray:
        """pixels (N,2), params (P,) or (N,P) -> rays (N,3) in the camera frame whose
        projection is the pixel (z = 1 for pinhole-based models, unit rays otherwise)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name}, {self.width}x{self.height})"


_RADIAL_NAME = re.compile(r"k\d*$")


class ColmapCalibration(Calibration):
    """A COLMAP camera model: residual = ``get_model(model_name).project`` − observed (px).

    Groups: ``focal`` (f or fx, fy), ``principal_point`` (cx, cy), ``radial`` (k, k0..k6 and
    the FOV ω), ``tangential`` (p1, p2 / p0, p1), ``thin_prism`` (sx1, sy1 / s0..s3),
    ``extra`` (every parameter but focal and principal point: COLMAP's "extra params"), and
    every parameter name. Groups that would be empty are absent.
    """

    def __init__(self, model_name: str, width: int, height: int):
        self.model = get_model(model_name)
        self.name = model_name
        self.width, self.height = int(width), int(height)
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size {width}x{height} but expected positive width and height")
        names = self.param_names = self.model.param_names
        self.param_units = tuple("px" if n in ("f", "fx", "fy", "cx", "cy") else
                                 "rad" if n == "omega" else "1" for n in names)
        select = {
            "focal": lambda n: n in ("f", "fx", "fy"),
            "principal_point": lambda n: n in ("cx", "cy"),
            "radial": lambda n: bool(_RADIAL_NAME.match(n)) or n == "omega",
            "tangential": lambda n: bool(re.match(r"p\d$", n)),
            "thin_prism": lambda n: bool(re.match(r"(s\d|sx\d|sy\d)$", n)),
            "extra": lambda n: n not in ("f", "fx", "fy", "cx", "cy"),
        }
        self.groups = {g: tuple(i for i, n in enumerate(names) if keep(n))
                       for g, keep in select.items()}
        self.groups = {g: idx for g, idx in self.groups.items() if idx}
        self.groups.update({n: (i,) for i, n in enumerate(names)})

    def residual(self, points_in_cam, observed_px, params):
        X, p, uv = self._check(points_in_cam, params, observed_px)
        predicted, J_point, J_params = self.model.project(X, p)
        return predicted - uv, J_point, J_params

    def project(self, points_in_cam, params):
        X, p = self._check(points_in_cam, params)
        return self.model.project(X, p)[0]

    def unproject(self, pixels, params):
        return self.model.unproject(pixels, params)


def _lens_steps(radial: int, tangential: bool, affinity: str, first_k: int) -> list[Step]:
    """Brown distortion (K at ``first_k``.., then P1, P2; then b1, b2) with the affinity placed
    as paper 001 eq. (10): model 2 (none), 3 (before distortion), 4 (after distortion)."""
    terms = ([RadialTerm(radial)] if radial else []) + ([TangentialTerm()] if tangential else [])
    k = tuple(range(first_k, first_k + radial))
    j = first_k + radial
    # Brown/DBAT (P1, P2) are OpenCV's (p2, p1): the term takes them in its order (p1, p2)
    lens = [Step(Displace(*terms), k + ((j + 1, j) if tangential else ()))] if terms else []
    affine = Step(Affinity(), (j + 2 * tangential, j + 2 * tangential + 1))
    return {"none": lens, "before_distortion": [affine] + lens,
            "after_distortion": lens + [affine]}[affinity]


class PhotogrammetricCalibration(Calibration):
    """DBAT's Brown camera with c, (xp, yp) in mm (paper 001 eqs. 8–11).

    Parameters ``(c_mm, xp_mm, yp_mm, K1..K<radial>, [P1, P2], [b1, b2])``. ``formulation``:

    - ``"photogrammetric"`` (backward, Fig. 2): m = s·(u − W/2, v − H/2) − (xp, yp), corrected =
      D(m) | D(A(m)) | A(D(m)); r = (c·(X/Z, Y/Z) − corrected) / s, K in mm^-2i, P in mm^-1.
    - ``"computer_vision"`` (forward, Fig. 3): n = (X/Z, Y/Z), d = D(n) | D(A(n)) | A(D(n));
      predicted = (c/s)·d + (W/2 + xp/s, H/2 + yp/s); r = predicted − observed; K, P normalised.

    D(u) = u + u·Σ K_i r²ⁱ + (P1(r² + 2x²) + 2P2xy, 2P1xy + P2(r² + 2y²)); A(u) = [[1+b1, b2],
    [0, 1]]·u. Groups: ``focal`` (c), ``principal_point``, ``radial``, ``tangential``,
    ``affinity`` (b1, b2), ``extra`` (all but c, xp, yp), and every parameter name.
    """

    def __init__(self, *, formulation: str, pixel_size_mm: float, width: int, height: int,
                 radial: int = 3, tangential: int = 2, affinity: str = "none"):
        if formulation not in FORMULATIONS:
            raise ValueError(f"formulation={formulation!r} but expected one of {FORMULATIONS}")
        if affinity not in AFFINITIES:
            raise ValueError(f"affinity={affinity!r} but expected one of {AFFINITIES}")
        if tangential not in (0, 2):
            raise ValueError(f"tangential={tangential} but expected 0 or 2 (P1, P2)")
        if isinstance(radial, bool) or not isinstance(radial, (int, np.integer)) or radial < 0:
            raise ValueError(f"radial={radial!r} but expected a number of coefficients >= 0")
        self.formulation, self.affinity = formulation, affinity
        self.radial, self.tangential = int(radial), int(tangential)
        self.pixel_size_mm = float(pixel_size_mm)
        self.width, self.height = int(width), int(height)
        self.name = f"{formulation}(radial={radial}, tangential={tangential}, affinity={affinity})"
        backward = formulation == "photogrammetric"
        K = tuple(f"K{i + 1}" for i in range(radial))
        P = ("P1", "P2") if tangential else ()
        b = ("b1", "b2") if affinity != "none" else ()
        self.param_names = ("c_mm", "xp_mm", "yp_mm") + K + P + b
        self.param_units = (("mm",) * 3
                            + tuple(f"mm^-{2 * (i + 1)}" if backward else "1" for i in range(radial))
                            + (("mm^-1",) if backward else ("1",)) * len(P) + ("1",) * len(b))
        ks, ps, bs = (tuple(range(3, 3 + radial)), tuple(range(3 + radial, 3 + radial + len(P))),
                      tuple(range(3 + radial + len(P), self.num_params)))
        groups = {"focal": (0,), "principal_point": (1, 2), "radial": ks, "tangential": ps,
                  "affinity": bs, "extra": ks + ps + bs}
        self.groups = {g: idx for g, idx in groups.items() if idx}
        self.groups.update({n: (i,) for i, n in enumerate(self.param_names)})
        sensor = (self.pixel_size_mm, self.width, self.height)
        if backward:
            self._ideal = Chain([Step(PinholeProjection()), Step(FocalScaling(), (0,))])
            # the correction chain takes params[1:], so its indices are shifted by one
            self._correct = Chain([Step(PixelToSensor(*sensor)),
                                   Step(SubtractPrincipalPoint(), (0, 1))]
                                  + _lens_steps(self.radial, bool(tangential), affinity, 2))
        else:
            self._forward = Chain([Step(PinholeProjection())]
                                  + _lens_steps(self.radial, bool(tangential), affinity, 3)
                                  + [Step(FocalScaling(), (0,)), Step(PrincipalPoint(), (1, 2)),
                                     Step(SensorToPixel(*sensor))])

    def residual(self, points_in_cam, observed_px, params):
        X, p, uv = self._check(points_in_cam, params, observed_px)
        if self.formulation == "computer_vision":
            predicted, J_point, J_params = self._forward(X, p)
            return predicted - uv, J_point, J_params
        s = self.pixel_size_mm
        ideal, J_ideal, J_c = self._ideal(X, p[..., :1])
        corrected, _, J_corr = self._correct(uv, p[..., 1:])
        J_params = np.empty((len(X), 2, self.num_params))
        J_params[:, :, :1] = J_c / s
        J_params[:, :, 1:] = -J_corr / s
        return (ideal - corrected) / s, J_ideal / s, J_params

    def project(self, points_in_cam, params):
        X, p = self._check(points_in_cam, params)
        if self.formulation == "computer_vision":
            return self._forward(X, p)[0]
        return self._correct.inverse(self._ideal(X, p[..., :1])[0], p[..., 1:])

    def unproject(self, pixels, params):
        uv = check_points(pixels, 2, "pixels")
        p = check_params(params, len(uv), self.num_params)
        if self.formulation == "computer_vision":
            return self._forward.inverse(uv, p)
        ideal = self._correct(uv, p[..., 1:])[0] / np.reshape(p[..., 0], (-1, 1))
        return np.concatenate([ideal, np.ones((len(uv), 1))], axis=1)


def admissible(calibration: Calibration, refine: Sequence[str]) -> list[str]:
    """Check that ``refine`` (group or parameter names of ``calibration.groups``) can be
    refined; return warnings (strings) for refinable choices that a COLMAP write-back cannot
    represent.

    Raises ValueError saying why otherwise: a name unknown for this camera (the message lists
    the known ones), b1/b2 on a camera without affinity, radial/tangential on a camera without
    those terms. (A singular b1 + two focal lengths cannot arise: photogrammetric cameras have
    one principal distance and COLMAP models have no affinity.)
    """
    if isinstance(refine, str):
        raise ValueError(f"refine={refine!r} is a string but expected a sequence of names, "
                         f"e.g. [{refine!r}]")
    photo = isinstance(calibration, PhotogrammetricCalibration)
    known = ", ".join(calibration.groups)
    warnings = []
    for name in refine:
        if name in calibration.groups:
            continue
        if name in ("b1", "b2", "affinity"):
            why = ("the camera has affinity='none' (use before_distortion or after_distortion)"
                   if photo else "COLMAP models have no affinity (use a "
                   "PhotogrammetricCalibration with affinity before_distortion or after_distortion)")
        elif photo and name in ("radial", "tangential"):
            why = f"the camera has {name}=0"
        else:
            why = "it is not a group or parameter of this camera"
        raise ValueError(f"cannot refine {name!r} of {calibration.name}: {why}; known names: {known}")
    refined = {i for name in refine for i in calibration.groups[name]}
    if photo and "b2" in calibration.groups and calibration.groups["b2"][0] in refined:
        warnings.append(f"{calibration.name}: b2 (skew) has no COLMAP counterpart; writing the "
                        "camera back to a COLMAP model cannot represent it (the write-back is "
                        "the closest fit, see camera.fitting.colmap_from_calibration)")
    return warnings
