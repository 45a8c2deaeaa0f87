"""Data generation: scripted suturing (states, techniques, surgeon styles), trials, previews.

Everything random is drawn from explicit ``numpy.random.Generator`` objects derived from recorded
seeds; nothing reads global random state.
"""
