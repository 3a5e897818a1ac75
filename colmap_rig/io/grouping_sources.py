"""Read the files a GroupingOptions names (rig config JSON, frame map CSV) for ``group_images``."""

from __future__ import annotations

from colmap_rig.config import GroupingOptions
from colmap_rig.io.frame_map import read_frame_map
from colmap_rig.io.rig_config import read_rig_config


def read_grouping_sources(options: GroupingOptions) -> dict:
    """Keyword arguments ``rig_config`` / ``frame_map`` (parsed) for ``scene.grouping.group_images``."""
    return {
        "rig_config": None if options.rig_config is None else read_rig_config(options.rig_config),
        "frame_map": None if options.frame_map is None else read_frame_map(options.frame_map),
    }
