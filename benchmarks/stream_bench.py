"""Real-time latency on the CPU: milliseconds per frame of one causal stream, one thread.

For each model (the default StiseNetConfig sizes: t_obs 20, n_kin 40, n_vis 40, n_evt 4, e1/e2/M/D
64; variant ``stisenet``), a new frame arrives and its state logits are wanted:

- ``stream``: ``model.step(frame, state)``, one frame in, one output out (the recurrent state
  and the attention's last t_obs frames carried);
- ``window``: the paper's windowed mode, the baseline: the model runs over the t_obs-frame window
  ending at the frame (``model(window)``) and its last output is taken.

Models: ``kin`` (kinematics only, kin_dim 26: the two PSMs' features) and ``vis_kin_evt``
(vis+kin+evt, evt_dim 2, with the visual trunk's per-frame features cached: ``vis_features``,
what a frozen trunk gives; the trunk's own time per frame is not in the figure). Every figure is
the median of ``repeats`` passes over ``frames`` frames after a warm-up pass; the ratio
``window_over_stream`` is measured in the same run. ``torch.set_num_threads(1)`` while it runs.
"""

from __future__ import annotations

import os
import statistics
import time

import torch

T_OBS = 20  # the default StiseNetConfig.t_obs, checked below
MODELS = {
    "kin": {"modalities": ("kin",), "kin_dim": 26},
    "vis_kin_evt": {"modalities": ("vis", "kin", "evt"), "kin_dim": 26, "evt_dim": 2},
}


def _inputs(model, n: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """(1, n, ...) random model inputs of a stream: kin, evt and cached visual features as configured."""
    cfg = model.config
    inputs = {}
    if "vis" in cfg.modalities:
        inputs["vis_features"] = torch.rand(1, n, model.extractors["vis"].n_features, generator=generator)
    if "kin" in cfg.modalities:
        inputs["kin"] = torch.randn(1, n, cfg.kin_dim, generator=generator)
    if "evt" in cfg.modalities:
        inputs["evt"] = (torch.rand(1, n, cfg.evt_dim, generator=generator) < 0.1).float()
    return inputs


def _stream_pass(model, inputs: dict[str, torch.Tensor], n: int) -> float:
    """Seconds to step through n frames, one at a time."""
    state = None
    t0 = time.perf_counter()
    for t in range(n):
        _, state = model.step({k: v[:, t] for k, v in inputs.items()}, state)
    return time.perf_counter() - t0


def _window_pass(model, inputs: dict[str, torch.Tensor], n: int) -> float:
    """Seconds to read n frames in window mode: one t_obs-frame window ending at each."""
    t0 = time.perf_counter()
    for t in range(T_OBS - 1, T_OBS - 1 + n):
        model({k: v[:, t - T_OBS + 1:t + 1] for k, v in inputs.items()})["logits"][:, -1]
    return time.perf_counter() - t0


def _measure(overrides: dict, frames: int, repeats: int) -> dict:
    from stisenet.config import StiseNetConfig
    from stisenet.train import build_model

    torch.manual_seed(0)
    model = build_model(StiseNetConfig(**overrides)).eval()
    assert model.config.t_obs == T_OBS
    inputs = _inputs(model, frames + T_OBS, torch.Generator().manual_seed(0))
    times = {"stream": [], "window": []}
    with torch.inference_mode():
        _stream_pass(model, inputs, frames)  # warm-up
        _window_pass(model, inputs, frames)
        for _ in range(repeats):  # alternated, so both see the same machine load
            times["stream"].append(_stream_pass(model, inputs, frames))
            times["window"].append(_window_pass(model, inputs, frames))
    ms = {mode: 1000 * statistics.median(ts) / frames for mode, ts in times.items()}
    return {"stream_ms_per_frame": round(ms["stream"], 3), "window_ms_per_frame": round(ms["window"], 3),
            "window_over_stream": round(ms["window"] / ms["stream"], 2),
            "stream_ms_per_frame_runs": [round(1000 * t / frames, 3) for t in times["stream"]],
            "window_ms_per_frame_runs": [round(1000 * t / frames, 3) for t in times["window"]],
            "parameters": sum(p.numel() for p in model.parameters())}


def run(frames: int = 200, repeats: int = 5) -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    load_before = os.getloadavg()[0]
    try:
        results = {name: _measure(overrides, frames, repeats) for name, overrides in MODELS.items()}
    finally:
        torch.set_num_threads(threads)
    return {
        "model": "StiseNetConfig defaults (variant stisenet, t_obs 20, n_kin 40, n_vis 40, n_evt 4, "
                 "e1/e2/M/D 64), kin_dim 26, evt_dim 2; vis as cached trunk features (128 per frame)",
        "torch_threads": 1, "frames": frames, "repeats": repeats,
        **results,
        "load_average_1min_before": round(load_before, 2), "load_average_1min_after": round(os.getloadavg()[0], 2),
        "note": "ms per frame of one stream, median of the repeats; window = the t_obs-frame window ending at "
                "each frame (the paper's mode, the baseline), stream = model.step with the state carried",
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
