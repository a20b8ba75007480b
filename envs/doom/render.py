"""PNG previews of the scenario: the agent's own view, or a larger colour one for humans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import vizdoom as vzd
from PIL import Image

from envs.doom.env import ACTIONS
from envs.doom.scenario import Scenario, build


def save_png(image: np.ndarray, path: str | Path, scale: int = 1) -> Path:
    """Writes an (H, W), (1, H, W) or (H, W, 3) uint8 array as a PNG, enlarged `scale` times (nearest)."""
    array = np.asarray(image, dtype=np.uint8)
    if array.ndim == 3 and array.shape[0] == 1:
        array = array[0]
    if scale > 1:
        array = array.repeat(scale, axis=0).repeat(scale, axis=1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(array).save(path)
    return path


def preview(
    path: str | Path,
    scenario: Scenario | None = None,
    *,
    resolution: str = "RES_640X480",
    steps: int = 8,
    turns: int = 0,
    seed: int = 0,
    hud: bool = True,
) -> Path:
    """Writes a colour PNG of the player's view `steps` steps after the start, the last `turns` of them
    turning left (7 turns face north along the corridor); the others shoot, so monsters are in place."""
    scenario = scenario or Scenario()
    game = vzd.DoomGame()
    game.load_config(str(build(scenario)))
    game.set_screen_format(vzd.ScreenFormat.RGB24)
    game.set_screen_resolution(getattr(vzd.ScreenResolution, resolution))
    game.set_render_hud(hud)
    game.set_render_crosshair(hud)
    game.set_seed(seed)
    game.init()
    try:
        game.new_episode()
        buttons = dict(ACTIONS)
        for i in range(steps):
            name = "turn_left" if i >= steps - turns else "attack"
            game.make_action(list(buttons[name]), scenario.frame_skip)
        frame = game.get_state().screen_buffer
    finally:
        game.close()
    return save_png(frame, path)
