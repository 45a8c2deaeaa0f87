"""The model variants: which exist, which train adversarially, which are kinematics-only baselines.

The one registry every user reads (the model config's check, the losses, the trainer's model
choice, the CLI's choices and help, the evaluation tables and the robustness reference).

Examples
--------
>>> VARIANTS
('stisenet', 'no', 'na', 'lstm', 'tcn')
>>> ADVERSARIAL, BASELINES, REFERENCE
(('stisenet', 'no'), ('lstm', 'tcn'), 'na')
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ADVERSARIAL", "BASELINES", "REFERENCE", "REGISTRY", "VARIANTS", "Variant", "describe"]


@dataclass(frozen=True)
class Variant:
    """One model variant.

    Attributes
    ----------
    name : str
        Its name in configs and on the command line.
    description : str
        A few words for help texts.
    adversarial : bool
        It has a P2 side (the adversaries of the scheduled optimizer).
    baseline : bool
        A kinematics-only baseline of :mod:`stisenet.baselines` (no e1/e2, inputs ``kin`` only).
    """

    name: str
    description: str
    adversarial: bool = False
    baseline: bool = False


REGISTRY: dict[str, Variant] = {v.name: v for v in (
    Variant("stisenet", "the full model", adversarial=True),
    Variant("no", "nuisance only, no discriminator", adversarial=True),
    Variant("na", "non-adversarial: no E, R or P2"),
    Variant("lstm", "kinematics-only LSTM baseline", baseline=True),
    Variant("tcn", "kinematics-only TCN baseline", baseline=True),
)}
#: Every variant, in the order of the paper's tables.
VARIANTS: tuple[str, ...] = tuple(REGISTRY)
#: The variants with a P2 side.
ADVERSARIAL: tuple[str, ...] = tuple(n for n, v in REGISTRY.items() if v.adversarial)
#: The kinematics-only baselines.
BASELINES: tuple[str, ...] = tuple(n for n, v in REGISTRY.items() if v.baseline)
#: The reference model of the corruption error: the non-adversarial StiseNet.
REFERENCE = "na"


def describe(names=VARIANTS) -> str:
    """``"stisenet (the full model), no (...), ..."``: the variants for a help text."""
    return ", ".join(f"{n} ({REGISTRY[n].description})" for n in names)
