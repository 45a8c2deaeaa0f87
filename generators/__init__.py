"""Data generation: scripted suturing (states, techniques, surgeon styles), trials, previews.

Everything random is drawn from explicit ``numpy.random.Generator`` objects derived from recorded
seeds; nothing reads global random state.

Importing the package registers the Gymnasium id ``StiseBench/Suturing-v0``
(:mod:`generators.registration`) without importing MuJoCo; ``gymnasium.make`` loads the
environment (:mod:`generators.env`) when it makes one.
"""

from generators.registration import ENV_ID, register_envs

register_envs()

__all__ = ["ENV_ID", "register_envs"]
