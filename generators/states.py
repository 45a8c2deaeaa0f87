"""The native surgical-state vocabulary and its map to JIGSAWS suturing gestures.

Native vocabulary: the HERNIA-20 running-suture states S1-S11 of the StiseNet paper (Table II),
with the paper's mean durations in seconds. State id ``i`` (as stored in datasets, int16) is
``S{i+1}``; ``-1`` marks an unlabelled frame.

=====  ==========================================  ========  =======
id     state                                       mean (s)  JIGSAWS
=====  ==========================================  ========  =======
0      S1  reaching for the needle                 3.9       G1
1      S2  positioning the tip of the needle       3.3       G2
2      S3  pushing needle through the tissue       4.2       G3
3      S4  pulling tissue with left hand           3.6       G3
4      S5  transferring needle from left to right  3.7       G4
5      S6  orienting needle                        6.6       G8
6      S7  pulling suture with left hand           5.8       G6
7      S8  pulling suture with right hand          4.8       G10
8      S9  transferring needle from right to left  4.6       G6
9      S10 using right hand to tighten suture      4.3       G9
10     S11 adjusting endoscope                     3.8       —
=====  ==========================================  ========  =======

Why this map: JIGSAWS suturing uses G1-G6 and G8-G11 on a bench-top pad.
- S4 (counter-traction while the needle is in the tissue) has no JIGSAWS gesture. It happens
  within the needle drive, so it maps to G3.
- S8 (the right hand drawing more thread through) is G10, "loosening more suture".
- S10 is G9 literally.
- S9 (the left hand taking the emerged needle tip) begins JIGSAWS' G6, where the left hand
  grabs and pulls the needle out.
- S11 has no counterpart (JIGSAWS has no endoscope motion). Its frames are unlabelled (-1)
  in a JIGSAWS export.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class State:
    id: int
    code: str
    name: str
    mean_duration: float  # seconds, paper Table II (HERNIA-20)
    jigsaws: str | None


STATES: tuple[State, ...] = (
    State(0, "S1", "reaching for the needle", 3.9, "G1"),
    State(1, "S2", "positioning the tip of the needle", 3.3, "G2"),
    State(2, "S3", "pushing needle through the tissue", 4.2, "G3"),
    State(3, "S4", "pulling tissue with left hand", 3.6, "G3"),
    State(4, "S5", "transferring needle from left to right", 3.7, "G4"),
    State(5, "S6", "orienting needle", 6.6, "G8"),
    State(6, "S7", "pulling suture with left hand", 5.8, "G6"),
    State(7, "S8", "pulling suture with right hand", 4.8, "G10"),
    State(8, "S9", "transferring needle from right to left", 4.6, "G6"),
    State(9, "S10", "using right hand to tighten suture", 4.3, "G9"),
    State(10, "S11", "adjusting endoscope", 3.8, None),
)
BY_CODE = {s.code: s for s in STATES}
STATE_CODES: tuple[str, ...] = tuple(s.code for s in STATES)
STATE_NAMES: tuple[str, ...] = tuple(f"{s.code} {s.name}" for s in STATES)
MEAN_DURATIONS: dict[str, float] = {s.code: s.mean_duration for s in STATES}
UNLABELLED = -1

#: The order of states within one throw of the running suture, by code. S4 is optional, S6-S2
#: may repeat (re-orienting), S11 may stand between any two states (see ``generators.suture``).
THROW_ORDER: tuple[str, ...] = ("S1", "S6", "S2", "S3", "S4", "S9", "S7", "S5", "S8", "S10")
OPTIONAL: frozenset[str] = frozenset({"S4"})


#: Legal order of a whole trial, over the state codes with consecutive repeats collapsed: per throw
#: an optional endoscope adjustment, then S1, one or more S6-S2 (re-orienting), S3, optional S4,
#: S9, S7, S5, S8, S10.
THROW_PATTERN = r"(S11 )?S1 (S6 S2 )+S3 (S4 )?S9 S7 S5 S8 S10 "


def grammar_errors(states, n_throws: int | None = None) -> list[str]:
    """Check a per-frame state sequence against the running-suture grammar.

    Parameters
    ----------
    states : array-like of int
        State ids per frame (-1 = unlabelled, which is an error here).
    n_throws : int, optional
        Expected number of throws.

    Returns
    -------
    list of str
        Empty when the sequence is legal; otherwise one message per problem.

    Examples
    --------
    >>> ids = [state_id(c) for c in "S1 S6 S2 S3 S9 S7 S5 S8 S10".split()]
    >>> grammar_errors(ids, n_throws=1)
    []
    >>> grammar_errors([state_id("S3"), state_id("S1")])
    ['state order S3 S1 does not match the running-suture grammar']
    """
    import re

    import numpy as np

    states = np.asarray(states)
    errors = []
    if np.any(states < 0):
        errors.append(f"{int(np.sum(states < 0))} unlabelled frames")
        states = states[states >= 0]
    if states.size == 0:
        return errors + ["no labelled frames"]
    keep = np.concatenate([[True], states[1:] != states[:-1]])
    codes = [STATES[i].code for i in states[keep]]
    text = " ".join(codes) + " "
    if not re.fullmatch(f"({THROW_PATTERN})+", text):
        errors.append(f"state order {' '.join(codes)} does not match the running-suture grammar")
    elif n_throws is not None and codes.count("S10") != n_throws:
        errors.append(f"{codes.count('S10')} throws, expected {n_throws}")
    return errors


def state_id(code: str) -> int:
    """Integer id of a state code (``"S3"`` -> 2)."""
    try:
        return BY_CODE[code].id
    except KeyError:
        raise ValueError(f"unknown state {code!r}; states are {', '.join(STATE_CODES)}") from None


def to_jigsaws(states):
    """Map native state ids (array-like of int, -1 unlabelled) to JIGSAWS gesture numbers (1-15; -1 none)."""
    import numpy as np

    lut = np.array([int(s.jigsaws[1:]) if s.jigsaws else -1 for s in STATES] + [-1])
    states = np.asarray(states)
    return lut[np.where(states < 0, len(STATES), states)]
