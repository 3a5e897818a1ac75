"""``cameras.yaml``: the adjusted calibrations in the ``cameras:`` schema ``--config`` reads."""

from __future__ import annotations

from pathlib import Path

_HEADER = """# The calibration adjusted by colmap-rig refine, in the `cameras:` schema of --config.
# Reuse it as it is (refine: [] holds every parameter) or set refine: to adjust again.
# Units: c_mm, xp_mm, yp_mm in mm (principal point from the image centre, x right, y down);
# photogrammetric K_i in mm^-2i, P in mm^-1; computer_vision K, P normalised; COLMAP parameters
# in COLMAP's units (px). image_values: the image-variant parameters per image group.
"""


def write_cameras_yaml(path: Path, entries: list[dict]) -> None:
    """Write ``{"cameras": entries}`` with a header explaining units and reuse."""
    import yaml

    text = yaml.safe_dump({"cameras": entries}, sort_keys=False, default_flow_style=None, width=110)
    Path(path).write_text(_HEADER + text)

