"""A short GIF of one episode as the network saw and drove it: cameras, LiDAR, steering, gate.

Each frame: the three (masked) cameras at half size; the LiDAR's range channel below them; a
steering bar (white: the network's command, green: the expert's at the same state); the chosen
sensor framed in yellow for MMEN; the time, the failure case, the gate's choice and, while the expert
drives after an intervention, "EXPERT" written in the corner.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mmx_bench.drive.episodes import EpisodeLog
from mmx_bench.sensors import LIDAR_INDEX, N_CAMS, SENSOR_NAMES
from mmx_bench.sim.truck import HZ

YELLOW = np.array([255, 220, 0], np.uint8)


def _frame(cams: np.ndarray, lidar: np.ndarray, command: float, expert: float, route: int, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    row = np.concatenate([c.transpose(1, 2, 0)[::2, ::2] for c in cams], 1)  # [60, 288, 3]
    h, w = row.shape[:2]
    rng = np.clip(lidar[0], 0.0, 1.0) ** 0.5  # range / max range; 0 = no return
    strip = (np.repeat(np.repeat(rng, 2, 0), 1, 1) * 255).astype(np.uint8)  # [32, 450]
    cols = np.linspace(0, strip.shape[1] - 1, w).astype(int)
    strip = np.repeat(strip[:, cols, None], 3, 2)
    bar = np.full((14, w, 3), 40, np.uint8)
    bar[:, w // 2] = 120
    for value, colour in ((expert, (0, 200, 0)), (command, (255, 255, 255))):
        if np.isfinite(value):
            x = int(np.rint((np.clip(value, -1, 1) + 1) / 2 * (w - 1)))
            bar[2:-2, max(x - 1, 0):x + 2] = colour
    img = np.concatenate([row, strip, bar], 0)
    if 0 <= route < N_CAMS:  # frame the chosen camera
        x0, x1 = route * (w // N_CAMS), (route + 1) * (w // N_CAMS) - 1
        img[:2, x0:x1], img[h - 2:h, x0:x1], img[:h, x0:x0 + 2], img[:h, x1 - 1:x1 + 1] = YELLOW, YELLOW, YELLOW, YELLOW
    elif route == LIDAR_INDEX:
        img[h:h + 2], img[h + 30:h + 32], img[h:h + 32, :2], img[h:h + 32, -2:] = YELLOW, YELLOW, YELLOW, YELLOW
    pil = Image.fromarray(np.repeat(np.repeat(img, 2, 0), 2, 1))
    ImageDraw.Draw(pil).text((6, 4), text, fill=(255, 255, 0))
    return np.asarray(pil)


def write_gif(path: Path, frames: list[tuple[np.ndarray, np.ndarray]], log: EpisodeLog, network: str,
              max_frames: int = 100) -> Path:
    """The first ``max_frames`` steps of ``log`` (whose inputs are ``frames``) as a GIF at the drive's 5 Hz."""
    import imageio.v3 as iio

    out = []
    for t, (cams, lidar) in enumerate(frames[:max_frames]):
        route = int(log.route[t])
        text = f"{network}  t={t / HZ:4.1f}s  case {int(log.case[t])}"
        if route >= 0:
            text += f"  gate: {SENSOR_NAMES[route]}"
        if not log.autonomous[t]:
            text += "  EXPERT"
        out.append(_frame(cams, lidar, float(log.command[t]), float(log.expert[t]), route, text))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.gif")
    iio.imwrite(tmp, np.stack(out), duration=1000 / HZ, loop=0)
    tmp.replace(path)
    return path
