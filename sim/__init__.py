"""Simulation core: scene composition, PSM/ECM kinematics and IK, rendering, recording.

``sim`` imports nothing from the rest of StiseBench. Typical use::

    from sim import SceneConfig, SurgicalScene, Renderer, Recorder

    scene = SurgicalScene(SceneConfig())
    renderer = Renderer(scene, width=256, height=256)
    frame = renderer.render()          # {"rgb", "mask", "depth"}
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before dm_control/mujoco pick a GL backend

from sim.scene import ARMS, PSMS, GraspError, SceneConfig, SurgicalScene
from sim.ik import IKResult, IKSolver, UnreachableError
from sim.render import MASK_CLASSES, Renderer
from sim.recorder import EVENT_NAMES, Recorder, kinematics_columns

__all__ = [
    "ARMS",
    "PSMS",
    "EVENT_NAMES",
    "GraspError",
    "IKSolver",
    "IKResult",
    "MASK_CLASSES",
    "Recorder",
    "Renderer",
    "SceneConfig",
    "SurgicalScene",
    "UnreachableError",
    "kinematics_columns",
]
