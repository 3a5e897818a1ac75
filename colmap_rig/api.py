"""The Python API: a drop-in refinement after pycolmap SfM.

    maps = pycolmap.incremental_mapping(database_path, image_path, output_path)
    result = colmap_rig.refine(maps[0], rig_config="rig_config.json")
    result.reconstruction.write(output_path)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from colmap_rig import pipeline
from colmap_rig.config import RefineOptions
from colmap_rig.io import colmap_model
from colmap_rig.solve.summary import SolveSummary


@dataclass(frozen=True, kw_only=True)
class RefineResult:
    """``reconstruction``: the refined pycolmap.Reconstruction (a new object; the input is not mutated);
    ``summary``: the solver's SolveSummary; ``report``: the report dict (as report.json);
    ``outcome``: everything else (scenes, problem, solution) for further statistics."""

    reconstruction: object
    summary: SolveSummary
    report: dict
    outcome: pipeline.RefineOutcome


def refine(reconstruction, *, rig_config: str | Path | list | None = None, frame_pattern: str | None = None,
           ref_sensor: str | None = None, options: RefineOptions = RefineOptions(), progress=None) -> RefineResult:
    """Group, average and adjust ``reconstruction`` (a pycolmap.Reconstruction).

    rig_config: path to a COLMAP rig config JSON, its parsed list, or ``pycolmap.read_rig_config(path)``'s
    list of ``pycolmap.RigConfig``; frame_pattern / ref_sensor as the
    CLI's ``--frame-pattern`` / ``--ref-sensor``; both override ``options.grouping``.
    """
    grouping = options.grouping
    parsed = None
    if isinstance(rig_config, (list, tuple)):
        parsed = list(rig_config)
    elif rig_config is not None:
        grouping = dataclasses.replace(grouping, rig_config=Path(rig_config))
    if frame_pattern is not None:
        grouping = dataclasses.replace(grouping, frame_pattern=frame_pattern)
    if ref_sensor is not None:
        grouping = dataclasses.replace(grouping, ref_sensor=ref_sensor)
    options = dataclasses.replace(options, grouping=grouping)
    scene = colmap_model.scene_from_reconstruction(reconstruction)
    outcome = pipeline.refine_scene(scene, options, parsed_rig_config=parsed, progress=progress)
    return RefineResult(reconstruction=colmap_model.updated_reconstruction(reconstruction, scene, outcome.scene),
                        summary=outcome.solution.summary, report=outcome.report, outcome=outcome)


def sfm(images: str | Path, out: str | Path, *, rig_config: str | Path | None = None, ref_sensor: str | None = None,
        sfm_options=None, options: RefineOptions = RefineOptions(), all_models: bool = False,
        overwrite: bool = False, html: bool = True, progress=None) -> dict:
    """Images → pycolmap SfM (COLMAP's rig workflow) → colmap-rig's final adjustment, as ``colmap-rig sfm``.

    ``images``: one folder per sensor (``<sensor>/<frame>``); ``rig_config``: COLMAP's rig config
    (default: one rig whose sensors are the folders, reference ``ref_sensor`` or the first);
    ``sfm_options``: :class:`colmap_rig.io.sfm.SfmOptions`. Writes ``out`` (database.db, sparse/,
    refined/, sfm.json) and returns the sfm report (its ``refined`` entries hold the adjustment reports).
    """
    from colmap_rig.io.sfm import SfmOptions

    grouping = options.grouping
    if rig_config is not None:
        grouping = dataclasses.replace(grouping, rig_config=Path(rig_config))
    if ref_sensor is not None:
        grouping = dataclasses.replace(grouping, ref_sensor=ref_sensor)
    return pipeline.sfm_images(Path(images), Path(out), dataclasses.replace(options, grouping=grouping),
                               sfm_options or SfmOptions(), overwrite=overwrite, all_models=all_models, html=html,
                               progress=progress)
