"""Recorded evaluation episodes (the Fig. 9 analogue): frames with the objective counters drawn on them."""

from __future__ import annotations

import io

import numpy as np
import pandas as pd
from PIL import Image, ImageDraw


def annotate(frame: np.ndarray, lines: list[str], scale: int = 3) -> Image.Image:
    """The frame enlarged `scale` times (nearest), with a text band of `lines` above it."""
    image = Image.fromarray(np.asarray(frame, dtype=np.uint8)).convert("RGB")
    image = image.resize((image.width * scale, image.height * scale), Image.Resampling.NEAREST)
    band = 14 * len(lines) + 6
    canvas = Image.new("RGB", (image.width, image.height + band), (0, 0, 0))
    canvas.paste(image, (0, band))
    draw = ImageDraw.Draw(canvas)
    for i, line in enumerate(lines):
        draw.text((4, 3 + 14 * i), line, fill=(255, 255, 0))
    return canvas


def episode_gif(frames: list[np.ndarray], trace: pd.DataFrame, objectives: tuple[str, ...], fps: float = 8.75) -> bytes:
    """A GIF of episode 0 of an evaluation: per frame, the step, the running count of each objective, the
    health and ammo where the env reports them, and the scheme's weights for the action taken."""
    if not frames:
        raise ValueError("no frames were recorded")
    episode = trace[trace["episode"] == 0].reset_index(drop=True)
    counts = episode[[f"r_{n}" for n in objectives]].cumsum().shift(fill_value=0)
    images = []
    for t, frame in enumerate(frames):
        lines = [f"step {t}"]
        if t < len(episode):
            row = episode.iloc[t]
            lines[0] += "  " + "  ".join(f"{n} {int(counts.iloc[t][f'r_{n}'])}" for n in objectives)
            state = "  ".join(f"{k} {row[k]:g}" for k in ("health", "ammo") if k in row)
            weights = " ".join(f"{row[f'w_{n}']:.2f}" for n in objectives)
            lines.append(f"{state}  w = [{weights}]".strip())
        else:
            totals = episode[[f"r_{n}" for n in objectives]].sum()
            lines[0] += "  " + "  ".join(f"{n} {int(totals[f'r_{n}'])}" for n in objectives) + "  (end)"
            lines.append("")
        images.append(annotate(frame, lines))
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return buf.getvalue()
