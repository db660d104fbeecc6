"""Generator presets: image size, clip length, camera counts, supersampling."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    name: str
    width: int
    height: int
    frames: int
    trackside: int       # trackside cameras
    test: int            # of which held out (split test)
    cars: int
    hemisphere: int      # hemisphere views per car at frame 0
    onboard: bool        # 7 per car
    drones: bool         # 3 drones
    supersample: int     # colour samples per pixel side (ground truth is always 1 sample at the centre)


PRESETS: dict[str, Preset] = {
    # for tests: must stay fast (< 15 s on 2 cores)
    "tiny": Preset("tiny", 160, 90, 12, 8, 2, 1, 16, False, False, 1),
    "demo": Preset("demo", 320, 180, 30, 12, 3, 2, 16, True, True, 1),
    # the paper's evaluation size; paper density would be ~1 camera / 1.5 m of track
    "full": Preset("full", 960, 540, 120, 48, 12, 2, 24, True, True, 2),
}

BASE_FPS = 30.0
