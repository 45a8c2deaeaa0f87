"""Task factors: suturing techniques and surgeon styles.

Both are recorded per trial as ground truth (``technique``, ``surgeon``): the latent ``l``
that StiseNet's discriminator works against and that DTW clustering should recover.

Techniques (how the seam is sewn):

- ``left_to_right``: horizontal seam, throws from the image's left to its right, every throw
  entering on the far side of the seam.
- ``right_to_left``: the same seam sewn from right to left.
- ``vertical_back_and_forth``: a vertical seam (running away from the camera), sewn from near to
  far. Every throw is driven across it from right to left, so the hands work back and forth
  across the seam while the suture advances away from the camera. The right-hand forehand is
  the drive both instruments can reach from the standard ports.

Surgeon styles: speed, path curvature and height, hesitation, re-orienting and re-grasping
habits, the use of optional states (pulling tissue), endoscope-adjustment and clutch habits.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Technique:
    name: str
    seam_angle: float        # rad, seam direction in the pad frame (0 = image horizontal)
    direction: int           # +1: throws in the seam's +along order, -1: reversed
    entry_side: int          # +1: enter on the seam's +across side (SceneConfig.stitch_points), -1: the other
    description: str


TECHNIQUES: dict[str, Technique] = {
    t.name: t for t in (
        Technique("left_to_right", 0.0, +1, +1, "horizontal seam, sewn left to right, entering far side"),
        Technique("right_to_left", 0.0, -1, +1, "horizontal seam, sewn right to left, entering far side"),
        Technique("vertical_back_and_forth", np.pi / 2, +1, -1,
                  "vertical seam, sewn near to far, each throw driven right to left across it"),
    )
}


@dataclass(frozen=True)
class SurgeonStyle:
    """How one (simulated) surgeon sutures. Probabilities are per opportunity (per throw).

    Attributes
    ----------
    speed : float
        Multiplies every state's mean duration (> 1 is slower).
    duration_sigma : float
        Log-normal spread of state durations (the draws have mean 1).
    hover : float
        Height (m) of approach points above grasp and tissue targets.
    curvature : float
        Sideways bulge of transit paths, as a fraction of their length.
    hesitation : float
        Fraction of each state's time spent idle before moving.
    reorient_prob : float
        Probability of re-orienting once more after a first positioning (S6 -> S2 -> S6 -> S2).
    regrasp_prob : float
        Probability of opening and re-closing the jaws once when grasping the needle.
    pull_tissue_prob : float
        Probability of the optional S4 (counter-traction with the left hand).
    camera_prob : float
        Probability of an endoscope adjustment (S11) before a throw.
    clutch_prob : float
        Probability of a clutch pause within a pulling state.
    """

    name: str
    speed: float = 1.0
    duration_sigma: float = 0.15
    hover: float = 0.008
    curvature: float = 0.15
    hesitation: float = 0.1
    reorient_prob: float = 0.2
    regrasp_prob: float = 0.2
    pull_tissue_prob: float = 0.5
    camera_prob: float = 0.5
    clutch_prob: float = 0.3

    def __post_init__(self) -> None:
        if self.speed <= 0 or self.duration_sigma < 0 or self.hover <= 0:
            raise ValueError(f"style {self.name!r}: speed and hover must be > 0, duration_sigma >= 0")
        if not 0 <= self.hesitation < 0.6:
            raise ValueError(f"style {self.name!r}: hesitation must be in [0, 0.6)")
        for f in ("reorient_prob", "regrasp_prob", "pull_tissue_prob", "camera_prob", "clutch_prob"):
            if not 0.0 <= getattr(self, f) <= 1.0:
                raise ValueError(f"style {self.name!r}: {f} must be a probability in [0, 1]")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


#: Five default surgeons. Speeds average 1.0 so that pooled state durations match the means.
SURGEONS: dict[str, SurgeonStyle] = {
    s.name: s for s in (
        SurgeonStyle("surgeon_a", speed=0.85, hover=0.006, curvature=0.05, hesitation=0.05,
                     reorient_prob=0.1, regrasp_prob=0.1, pull_tissue_prob=0.2, camera_prob=0.4, clutch_prob=0.2),
        SurgeonStyle("surgeon_b", speed=1.15, hover=0.012, curvature=0.3, hesitation=0.2,
                     reorient_prob=0.4, regrasp_prob=0.4, pull_tissue_prob=0.8, camera_prob=0.6, clutch_prob=0.5),
        SurgeonStyle("surgeon_c", speed=1.0, hover=0.009, curvature=0.15, hesitation=0.1,
                     reorient_prob=0.2, regrasp_prob=0.2, pull_tissue_prob=0.5, camera_prob=0.5, clutch_prob=0.3),
        SurgeonStyle("surgeon_d", speed=0.9, hover=0.007, curvature=0.25, hesitation=0.15,
                     reorient_prob=0.3, regrasp_prob=0.1, pull_tissue_prob=0.0, camera_prob=0.7, clutch_prob=0.1),
        SurgeonStyle("surgeon_e", speed=1.1, hover=0.011, curvature=0.1, hesitation=0.05,
                     reorient_prob=0.05, regrasp_prob=0.3, pull_tissue_prob=1.0, camera_prob=0.3, clutch_prob=0.4),
    )
}


def get_technique(name: str) -> Technique:
    try:
        return TECHNIQUES[name]
    except KeyError:
        raise ValueError(f"unknown technique {name!r}; choose from {', '.join(TECHNIQUES)}") from None


def get_surgeon(name: str) -> SurgeonStyle:
    try:
        return SURGEONS[name]
    except KeyError:
        raise ValueError(f"unknown surgeon {name!r}; choose from {', '.join(SURGEONS)}") from None
