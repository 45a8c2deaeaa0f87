"""Gymnasium registration of the suturing environment, importable without MuJoCo.

``import generators`` calls :func:`register_envs`, so after it ``gymnasium.make`` knows
:data:`ENV_ID`; the environment class (:class:`generators.env.SuturingEnv`, which loads MuJoCo) is
imported only when an environment is made, through the entry-point string::

    import gymnasium as gym
    import generators

    gym.register_envs(generators)  # a no-op that tells linters the import is used
    env = gym.make("StiseBench/Suturing-v0", n_throws=1, width=64, height=64)
"""

from __future__ import annotations

import math

__all__ = ["ENTRY_POINT", "ENV_ID", "MAX_EPISODE_STEPS", "max_episode_steps", "register_envs"]

ENV_ID = "StiseBench/Suturing-v0"
ENTRY_POINT = "generators.env:SuturingEnv"


def max_episode_steps(n_throws: int = 4, duration_scale: float = 1.0, fps: float = 10.0) -> int:
    """About twice the scripted surgeon's mean time for a suture (every state once a throw), in frames,
    rounded up to a hundred. The defaults are :class:`generators.suture.TaskSpec`'s.

    Examples
    --------
    >>> max_episode_steps(n_throws=1, duration_scale=0.2)
    200
    """
    from generators.states import MEAN_DURATIONS

    per_throw = sum(MEAN_DURATIONS.values()) * duration_scale
    return int(math.ceil(2.0 * per_throw * n_throws * fps / 100.0) * 100)


#: Step limit of the registered id (``TimeLimit``), for the default task (4 throws at 10 Hz).
MAX_EPISODE_STEPS = max_episode_steps()


def register_envs() -> None:
    """Register :data:`ENV_ID` with Gymnasium (idempotent).

    Examples
    --------
    >>> import gymnasium as gym
    >>> register_envs()
    >>> gym.spec(ENV_ID).max_episode_steps == MAX_EPISODE_STEPS
    True
    """
    import gymnasium as gym

    if ENV_ID in gym.registry:
        return
    gym.register(id=ENV_ID, entry_point=ENTRY_POINT, max_episode_steps=MAX_EPISODE_STEPS)
