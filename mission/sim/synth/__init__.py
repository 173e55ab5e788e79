"""Synthetic survey generator: procedural scenes, a pinhole height-field renderer, survey
flights with noisy odometry, and bundles with ground truth (``dropzone synth``)."""

from mission.sim.synth.flight import T_BODY_CAMERA, FlightSpec, SurveyFlight, fly_survey, noisy_odometry
from mission.sim.synth.generate import (
    SynthParams,
    SynthResult,
    camera_for,
    plan_scene,
    scene_from_bundle,
    synthesize,
    synthesize_with_stats,
)
from mission.sim.synth.render import Renderer, RenderOptions, render_view
from mission.sim.synth.scene import SCENE_KINDS, SynthScene, make_scene
from mission.sim.synth.truth import TraversabilityCriteria, traversability_truth

__all__ = [
    "SCENE_KINDS",
    "SynthScene",
    "make_scene",
    "Renderer",
    "RenderOptions",
    "render_view",
    "T_BODY_CAMERA",
    "FlightSpec",
    "SurveyFlight",
    "fly_survey",
    "noisy_odometry",
    "SynthParams",
    "SynthResult",
    "camera_for",
    "plan_scene",
    "scene_from_bundle",
    "synthesize",
    "synthesize_with_stats",
    "TraversabilityCriteria",
    "traversability_truth",
]
