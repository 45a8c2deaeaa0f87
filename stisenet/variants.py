"""The model variants: which exist, which train adversarially, which are kinematics-only baselines.

The one registry every user reads (the model config's check, the losses, the trainer's model
choice, the CLI's choices and help, the evaluation tables and the robustness reference), and the
schedule of an adversarial variant counted out: which side each update trains, and training
budgets in P1 updates.

Budgets. Comparing an adversarial model with a non-adversarial one at equal *updates* gives the
former's predictor only ``p1_steps / (p1_steps + p2_steps)`` of the latter's training (a sixth
at the paper's 1:5), so a budget is counted in one of :data:`BUDGET_UNITS`: ``"updates"``
(every update counts one) or ``"p1"`` (P1, predictor, updates only; for a non-adversarial model
the two are the same). :func:`updates_for_budget` turns a budget into the updates a run makes,
:func:`budget_done` counts a run's updates back in the unit; both follow :func:`phase_at`, the
schedule :class:`stisenet.schedule.ScheduledAdversarialOptimizer` steps through. The functions
read a :class:`~stisenet.config.StiseNetConfig`'s ``variant``, ``p1_steps`` and ``p2_steps``.

Examples
--------
>>> VARIANTS
('stisenet', 'no', 'na', 'lstm', 'tcn')
>>> ADVERSARIAL, BASELINES, REFERENCE
(('stisenet', 'no'), ('lstm', 'tcn'), 'na')
>>> from stisenet.config import StiseNetConfig
>>> cfg = StiseNetConfig(variant="stisenet", p1_steps=1, p2_steps=5, warmup_steps=0)  # the paper's 1:5
>>> [phase_at(i, cfg) for i in range(7)]
['p1', 'p2', 'p2', 'p2', 'p2', 'p2', 'p1']
>>> updates_for_budget(3, "p1", cfg), budget_done(13, "p1", cfg), budget_done(12, "p1", cfg)
(13, 3, 2)
>>> warm = StiseNetConfig(variant="stisenet", p1_steps=1, p2_steps=1, warmup_steps=2)
>>> [phase_at(i, warm) for i in range(6)], updates_for_budget(4, "p1", warm)
(['warmup', 'warmup', 'p1', 'p2', 'p1', 'p2'], 5)
>>> updates_for_budget(3, "p1", StiseNetConfig(variant="na"))
3
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # stisenet.config imports this module
    from stisenet.config import StiseNetConfig

__all__ = ["ADVERSARIAL", "BASELINES", "BUDGET_UNITS", "P1_PHASES", "PHASES", "REFERENCE", "REGISTRY", "VARIANTS",
           "Variant", "budget_done",
           "describe", "p1_updates", "phase_at", "updates_for_budget"]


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


#: How a training budget is counted: every update, or P1 (predictor) updates only.
BUDGET_UNITS = ("updates", "p1")


#: What one update trains (:func:`phase_at`): P1 with the adversarial terms (``"p1"``), P2 (``"p2"``),
#: P1 without them before adversarial training starts (``"warmup"``), or both sides at once through
#: gradient reversal (``"joint"``). All but ``"p2"`` are P1 (predictor) updates.
PHASES = ("p1", "p2", "warmup", "joint")
P1_PHASES = ("p1", "warmup", "joint")


def phase_at(step: int, config: StiseNetConfig) -> str:
    """The phase (:data:`PHASES`) of update ``step`` (0-based) of a run of ``config``.

    A non-adversarial model makes P1 updates only. An adversarial one makes ``warmup_steps``
    warm-up updates, then either joint updates (``adversary`` ``"reversal"``) or cycles of
    ``p1_steps`` P1 and ``p2_steps`` P2 updates (``"alternate"``).
    """
    if config.variant not in ADVERSARIAL:
        return "p1"
    if step < config.warmup_steps:
        return "warmup"
    if config.adversary == "reversal":
        return "joint"
    step -= config.warmup_steps
    return "p1" if step % (config.p1_steps + config.p2_steps) < config.p1_steps else "p2"


def p1_updates(updates: int, config: StiseNetConfig) -> int:
    """How many of the first ``updates`` updates of a run of ``config`` are P1 updates."""
    if config.variant not in ADVERSARIAL or config.adversary == "reversal":
        return updates
    warmup = min(updates, config.warmup_steps)
    cycles, rest = divmod(updates - warmup, config.p1_steps + config.p2_steps)
    return warmup + cycles * config.p1_steps + min(rest, config.p1_steps)


def updates_for_budget(budget: int, unit: str, config: StiseNetConfig) -> int:
    """The updates a run of ``config`` makes for a budget: the fewest after which ``budget`` units are done.

    Parameters
    ----------
    budget : int
        The budget, >= 0, in ``unit``.
    unit : {"updates", "p1"}
        ``"p1"``: the run stops right after its ``budget``-th P1 update (the P2 updates of that
        cycle are not made); ``"updates"``: after ``budget`` updates.
    config : StiseNetConfig
        The model: its variant and ``p1_steps``/``p2_steps``.

    Returns
    -------
    int
        Total updates (P1 and P2); ``p1_updates`` of it is ``budget`` for unit ``"p1"``.
    """
    if unit not in BUDGET_UNITS:
        raise ValueError(f"budget unit {unit!r}; use one of {', '.join(BUDGET_UNITS)}")
    if (unit == "updates" or budget <= config.warmup_steps or config.variant not in ADVERSARIAL
            or config.adversary == "reversal"):
        return budget
    cycle, offset = divmod(budget - config.warmup_steps - 1, config.p1_steps)  # the last P1 update's cycle, place
    return config.warmup_steps + cycle * (config.p1_steps + config.p2_steps) + offset + 1


def budget_done(updates: int, unit: str, config: StiseNetConfig) -> int:
    """The budget spent by the first ``updates`` updates, in ``unit`` (see :func:`updates_for_budget`)."""
    if unit not in BUDGET_UNITS:
        raise ValueError(f"budget unit {unit!r}; use one of {', '.join(BUDGET_UNITS)}")
    return updates if unit == "updates" else p1_updates(updates, config)
