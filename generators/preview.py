"""Previews of a trial: an image strip (PNG) and a video (MP4), with the state overlaid."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from generators.states import STATES

# One colour per state (RGB), for the state bar under each frame.
PALETTE = np.array([
    [230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48], [145, 30, 180],
    [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212], [0, 128, 128],
], np.uint8)


def annotate(rgb: np.ndarray, state: int, t: float, events: dict[str, int] | None = None,
             scale: int = 1) -> np.ndarray:
    """Frame (H, W, 3) uint8, upscaled by `scale`, with the state name, time and active events."""
    img = cv2.resize(rgb, (rgb.shape[1] * scale, rgb.shape[0] * scale), interpolation=cv2.INTER_NEAREST) \
        if scale > 1 else rgb.copy()
    h, w = img.shape[:2]
    bar = max(12, h // 10)
    out = np.zeros((h + bar, w, 3), np.uint8)
    out[:h] = img
    if 0 <= state < len(STATES):
        out[h:] = PALETTE[state]
        label = f"{STATES[state].code} {STATES[state].name}"
    else:
        label = "unlabelled"
    font = max(0.3, bar / 30)
    cv2.putText(out, label[: max(4, w // int(9 * font + 1))], (3, h + bar - 4), cv2.FONT_HERSHEY_SIMPLEX,
                font, (0, 0, 0), 1, cv2.LINE_AA)
    tags = [f"{t:5.1f}s"] + [k for k, v in (events or {}).items() if v]
    cv2.putText(out, " ".join(tags), (3, int(12 * font / 0.4)), cv2.FONT_HERSHEY_SIMPLEX, font,
                (255, 255, 255), 1, cv2.LINE_AA)
    return out


def image_strip(arrays: dict[str, np.ndarray], path: str | Path, n: int = 8, columns: int = 4,
                event_names: list[str] | None = None) -> Path:
    """Write `n` evenly spaced annotated frames as a grid PNG; returns the path."""
    rgb, state, time = arrays["rgb"], arrays["state"], arrays["time"]
    idx = np.linspace(0, len(rgb) - 1, n).round().astype(int)
    scale = max(1, 256 // rgb.shape[1])
    tiles = [annotate(rgb[i], int(state[i]), float(time[i]), _events(arrays, i, event_names), scale) for i in idx]
    rows = [np.concatenate(tiles[r:r + columns] + [np.zeros_like(tiles[0])] * (columns - len(tiles[r:r + columns])),
                           axis=1) for r in range(0, len(tiles), columns)]
    grid = np.concatenate(rows, axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), grid[..., ::-1]):
        raise OSError(f"could not write {path}")
    return path


def video(arrays: dict[str, np.ndarray], path: str | Path, fps: float,
          event_names: list[str] | None = None) -> Path:
    """Write an MP4 (H.264 through imageio-ffmpeg) of every frame with the state overlaid."""
    import imageio.v2 as imageio

    rgb = arrays["rgb"]
    scale = max(1, 256 // rgb.shape[1])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=2,
                            ffmpeg_log_level="error") as w:
        for i in range(len(rgb)):
            w.append_data(annotate(rgb[i], int(arrays["state"][i]), float(arrays["time"][i]),
                                   _events(arrays, i, event_names), scale))
    return path


def _events(arrays: dict[str, np.ndarray], i: int, names: list[str] | None) -> dict[str, int] | None:
    if names is None or "events" not in arrays:
        return None
    return {n: int(v) for n, v in zip(names, arrays["events"][i])}
