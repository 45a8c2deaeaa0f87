"""What a process reuses instead of recomputing, each against recomputing it in the same run.

- ``plans``: generating the same vertical-seam episode's scene at two sweep levels in one process
  (what ``stise sweep`` with one worker, or ``stise shift``'s test sweep, does for each level):
  the throw plan kept from the first level (:func:`generators.suture.plan_throws`) against
  searching it again for the second. Timed: the second level's ``run_trial``, simulated without
  rendering (rendering, which the plan does not touch, would add the same time to both sides).
- ``masks``: the visual features of a dataset's videos for three vision models that share one
  frozen U-Net but not their trunks (three seeds' runs, the mask-channel filters differ), as one
  ``stise suite score`` or ``stise shift`` process reads them (``compute_visual_features``):
  masks kept by the U-Net (:mod:`stisenet.unet`) against predicted for every model.

Neither reuse changes a result (the tests check the arrays); the figures are speedups of the part
of the work they touch, not of a whole command.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

REPEATS = 3  # the fastest of these counts (other load on a shared machine only ever adds time)
TASK = {"technique": "vertical_back_and_forth", "surgeon": "surgeon_c", "n_throws": 1, "duration_scale": 0.2}
DATA = {"trials": {"per_combination": 1}, "image": {"width": 64, "height": 64, "modalities": ["rgb"]}}
MODEL = {"modalities": ["vis"], "image_size": 64}  # the paper's trunk (vis_width 16, vis_depth 4)


def _plans() -> dict:
    from generators import suture

    task = suture.TaskSpec(**TASK)

    def level(kept: bool) -> float:
        suture._PLANS.clear()
        suture.run_trial(task, seed=1)  # the first level plans
        if not kept:
            suture._PLANS.clear()
        start = time.perf_counter()
        suture.run_trial(task, seed=1)
        return time.perf_counter() - start

    fresh, kept = [], []
    for _ in range(REPEATS):
        fresh.append(level(kept=False))
        kept.append(level(kept=True))
    return {"task": TASK, "seconds_second_level_planned_again": round(min(fresh), 3),
            "seconds_second_level_plan_kept": round(min(kept), 3),
            "speedup": round(min(fresh) / min(kept), 2)}


def _masks() -> dict:
    from generators.dataset import write_dataset
    from generators.spec import load_spec
    from stisenet import unet as unet_module
    from stisenet.config import StiseNetConfig
    from stisenet.data import open_dataset
    from stisenet.train import VisualFeatureStiseNet
    from stisenet.windows import InputSpec, compute_visual_features

    tmp = Path(tempfile.mkdtemp(prefix="stise-reuse-bench-"))
    try:
        write_dataset(load_spec(preset="tiny", overrides=DATA), tmp / "data", progress=False)
        trials = list(open_dataset(tmp / "data"))
        config = StiseNetConfig.from_dict(MODEL | {"variant": "na"})
        torch.manual_seed(0)
        unet = unet_module.UNet(3, width=config.vis_width, depth=config.vis_depth).freeze()
        models = []
        for seed in range(3):
            torch.manual_seed(seed)
            model = VisualFeatureStiseNet(config, unet).eval()
            model.extractors["vis"].init_from_unet(unet)
            models.append(model)
        spec = InputSpec(modalities=("vis",), image_size=config.image_size, in_channels=3)

        def read(kept: bool) -> float:
            unet_module.clear_masks()
            start = time.perf_counter()
            for model in models:
                if not kept:
                    unet_module.clear_masks()
                compute_visual_features(trials, spec, model.frame_features)
            return time.perf_counter() - start

        fresh, kept = [], []
        for _ in range(REPEATS):
            fresh.append(read(kept=False))
            kept.append(read(kept=True))
        frames = sum(len(spec.frames(t)) for t in trials) * len(models)
        return {"dataset": f"tiny preset, {len(trials)} episodes, 64x64", "models": len(models),
                "model_frames_read": frames, "torch_threads": torch.get_num_threads(),
                "ms_per_frame_masks_predicted_each_time": round(1e3 * min(fresh) / frames, 3),
                "ms_per_frame_masks_kept": round(1e3 * min(kept) / frames, 3),
                "speedup": round(min(fresh) / min(kept), 2)}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run() -> dict:
    return {"plans": _plans(), "masks": _masks(), "repeats": REPEATS,
            "note": "each figure is the fastest of `repeats` runs, the two sides taken in turn; masks: the "
                    "first model predicts them in both, so the best speedup for 3 models is 3 / (1 + 2 t) "
                    "with t the trunk's share of reading a frame"}
