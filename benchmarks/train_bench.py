"""Training throughput on the CPU: windows/s with vis+kin+evt on a tiny generated dataset, with the
frozen visual trunk's features cached (``freeze_vis_trunk``) against a trunk trained on the images,
and the data loader's share of the step time (target <= 10 %), all measured in the same run.

The update loop is :class:`stisenet.train._Trainer`'s own (same data loader, sampler, scheduled
optimizer), timed per update: ``wait`` is the time spent getting the next batch from the loader,
``compute`` the optimizer step on it; the loader share is wait / (wait + compute) summed over the
timed updates, and, less sensitive to other processes on shared cores, median wait / median update. The first
updates (one P1:P2 cycle) are warm-up and not timed; the timed updates are whole cycles, so P1
and P2 updates are in their schedule's proportion. Set-up (reading the dataset into windows and,
when cached, running the trunk once over every frame) is reported separately.
"""

from __future__ import annotations

import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

SPEC = {"trials": {"per_combination": 1}, "image": {"width": 64, "height": 64, "modalities": ["rgb", "mask"]}}
MODEL = {"modalities": ["vis", "kin", "evt"], "image_size": 64}  # the paper's sizes otherwise (t_obs 20, n_* 40 ...)
BATCH = 16


def _measure(trials, out: Path, *, cached: bool, cycles: int) -> dict:
    from stisenet.distributed import ProcessGroup
    from stisenet.train import TrainConfig, _to_device, _Trainer

    config = TrainConfig.from_dict({"model": MODEL, "batch_size": BATCH, "stride": 2, "freeze_vis_trunk": cached,
                                    "ckpt_every": 10**6})
    t0 = time.perf_counter()
    trainer = _Trainer(config, trials, [], out, ProcessGroup.from_env("cpu"), progress=False)
    trainer._restore(resume=False)
    setup = time.perf_counter() - t0
    cycle = config.model.p1_steps + config.model.p2_steps
    warmup, timed = cycle, cycles * cycle
    batches = trainer._batches(warmup + timed)
    waits, computes, windows = [], [], 0
    for i in range(warmup + timed):
        t0 = time.perf_counter()
        _, batch = next(batches)
        t1 = time.perf_counter()
        trainer.optimizer.step(_to_device(batch, trainer.device))
        t2 = time.perf_counter()
        if i >= warmup:
            waits.append(t1 - t0)
            computes.append(t2 - t1)
            windows += len(batch["state"])
    wait, total = sum(waits), sum(waits) + sum(computes)
    totals = [w + c for w, c in zip(waits, computes)]
    return {"windows_per_s": windows / total, "step_ms": 1000 * total / timed, "loader_wait_ms": 1000 * wait / timed,
            "loader_share": wait / total, "loader_share_median": statistics.median(waits) / statistics.median(totals),
            "setup_s": setup, "timed_updates": timed, "windows_per_epoch": len(trainer.loader.dataset)}


def run(cycles: int = 3) -> dict:
    from generators.dataset import write_dataset
    from generators.spec import load_spec
    from stisenet.data import open_dataset

    tmp = Path(tempfile.mkdtemp(prefix="stise-train-bench-"))
    try:
        write_dataset(load_spec(preset="tiny", overrides=SPEC), tmp / "data", progress=False)
        trials = list(open_dataset(tmp / "data"))
        cached = _measure(trials, tmp / "cached", cached=True, cycles=cycles)
        images = _measure(trials, tmp / "images", cached=False, cycles=cycles)
        r = lambda x, n=3: round(float(x), n)  # noqa: E731
        return {
            "dataset": f"tiny preset, {len(trials)} episodes, {sum(t.n_frames for t in trials)} frames, 64x64",
            "model": "vis+kin+evt, paper sizes (t_obs 20, n_vis/n_kin 40, n_evt 4), vis_width 16, vis_depth 4",
            "batch_windows": BATCH, "torch_threads": torch.get_num_threads(),
            "windows_per_s_cached_features": r(cached["windows_per_s"], 1),
            "windows_per_s_trained_trunk": r(images["windows_per_s"], 1),
            "speedup_cached_vs_trained_trunk": r(cached["windows_per_s"] / images["windows_per_s"], 2),
            "step_ms_cached_features": r(cached["step_ms"], 1), "step_ms_trained_trunk": r(images["step_ms"], 1),
            "loader_share_cached_features": r(cached["loader_share"], 4),
            "loader_share_trained_trunk": r(images["loader_share"], 4),
            "loader_share_median_cached_features": r(cached["loader_share_median"], 4),
            "loader_share_median_trained_trunk": r(images["loader_share_median"], 4),
            "loader_wait_ms_cached_features": r(cached["loader_wait_ms"], 2),
            "loader_wait_ms_trained_trunk": r(images["loader_wait_ms"], 2),
            "target_loader_share_max": 0.10,
            "setup_s_cached_features": r(cached["setup_s"], 2), "setup_s_trained_trunk": r(images["setup_s"], 2),
            "timed_updates_each": cached["timed_updates"],
            "note": "loader share = time waiting for the next batch / (that + the optimizer step), summed over the "
                    "timed updates (the _median variant: median wait / median update, robust to other load on "
                    "shared cores); num_workers 0; set-up (windowing, and for the cache one trunk pass over every "
                    "frame) is not in windows/s",
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
