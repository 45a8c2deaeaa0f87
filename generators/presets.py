"""Shipped dataset presets (``--preset tiny|demo|invariance|default``), as plain spec dicts.

- ``tiny``: 64x64, three short episodes (one throw each, one per technique): for tests.
- ``demo``: what ``make demo`` uses: small images, short sutures, nuisances randomised.
- ``invariance``: the demo's episodes three times over (3 techniques x 5 surgeons x 3, 45 short
  sutures, 64x64): the data of the invariance and train-clean/test-shifted experiments, enough
  trials per surgeon and technique for held-out-technique splits and for a visual model. About
  3 minutes with ``--workers 2`` on 2 cores (docs/benchmarks.md).
- ``default``: the paper's setting: 256x256 at 10 Hz, full four-throw sutures, every technique x
  surgeon twice, every nuisance randomised, leave-one-surgeon-out style split (surgeon_e tests).
"""

PRESETS: dict[str, dict] = {
    "tiny": {
        "name": "tiny",
        "seed": 0,
        "trials": {"surgeons": ["surgeon_c"], "per_combination": 1, "n_throws": 1, "duration_scale": 0.2},
        "image": {"width": 64, "height": 64},
        "nuisance": {},
        "splits": {"by": "random", "val": 0.0, "test": 0.0},
    },
    "demo": {
        "name": "demo",
        "seed": 1,
        "trials": {"per_combination": 1, "n_throws": 2, "duration_scale": 0.35},
        "image": {"width": 64, "height": 64},
        "nuisance": {"*": "random"},
        "splits": {"by": "surgeon", "val": ["surgeon_d"], "test": ["surgeon_e"]},
    },
    "invariance": {
        "name": "invariance",
        "seed": 3,
        "trials": {"per_combination": 3, "n_throws": 2, "duration_scale": 0.35},
        "image": {"width": 64, "height": 64},
        "nuisance": {"*": "random"},
        "splits": {"by": "surgeon", "val": ["surgeon_d"], "test": ["surgeon_e"]},
    },
    "default": {
        "name": "default",
        "seed": 2,
        "trials": {"per_combination": 2, "n_throws": 4, "duration_scale": 1.0},
        "image": {"width": 256, "height": 256},
        "nuisance": {"*": "random"},
        "splits": {"by": "surgeon", "val": ["surgeon_d"], "test": ["surgeon_e"]},
    },
}
