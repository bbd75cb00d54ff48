"""Synthetic stereo scenes in the KITTI object layout (``tlnet synth``).

KITTI cannot be downloaded everywhere; this renders street scenes with a ray
caster (numpy, CPU) from two KITTI-like rectified cameras and writes them exactly as
KITTI lays out its object benchmark, so training, inference, evaluation and tests
read them through the same code as real KITTI. See ``docs/synthetic.md``.

Modules: ``camera`` (calibration, rays), ``textures``, ``shapes`` (object part
models and materials), ``scene`` (scene description, random sampler), ``render``
(ray casting one view), ``generate`` (labels, files, datasets, summaries). The v2 scene
style (``--scenes v2``): ``street`` (street layouts, parked rows, occluders, the camera's
settings), ``shapes_v2`` (car bodies, paints, occluder models, curved parts), ``look``
(HDR lighting, textures, shadows, reflections) and ``photo`` (the camera response).

Main entry points::

    generate_dataset(out, frames, seed=0, ...) -> stats dict   # what `tlnet synth` runs
    render_frame(index, seed=0, width, height) -> SynthFrame   # one random frame in memory
    render_frame(index, seed=0, scenes="v2")                   # the same, a v2 street
    render_scene(make_scene(types, boxes), width, height)      # a hand-built scene
    render_scene(make_street_scene(types, boxes, occluders))   # a hand-built v2 scene
"""

from .camera import camera_center, make_calib, pixel_rays
from .generate import (
    DIFFICULTY,
    OCCLUSION_THRESHOLDS,
    SynthFrame,
    difficulty_of,
    format_stats,
    frame_rng,
    generate_dataset,
    make_contact_sheet,
    make_labels,
    occlusion_level,
    render_frame,
    render_scene,
    write_frame,
)
from .render import View, render_view
from .scene import SCENE_STYLES, Background, Scene, SceneObject, default_background, make_scene, sample_scene
from .street import Street, make_street_scene, sample_street_scene

__all__ = [
    "Background", "DIFFICULTY", "OCCLUSION_THRESHOLDS", "SCENE_STYLES", "Scene", "SceneObject", "Street",
    "SynthFrame", "View", "camera_center", "default_background", "difficulty_of", "format_stats", "frame_rng",
    "generate_dataset", "make_calib", "make_contact_sheet", "make_labels", "make_scene", "make_street_scene",
    "occlusion_level", "pixel_rays", "render_frame", "render_scene", "render_view", "sample_scene",
    "sample_street_scene", "write_frame",
]
