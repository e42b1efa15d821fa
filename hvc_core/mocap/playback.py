"""Kinematic playback of a clip on the humanoid, rendered by the third-person camera."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hvc_core.mocap.clip import Clip
from hvc_core.sim.humanoid import floor_model
from hvc_core.sim.physics import HumanoidSim
from hvc_core.sim.render import tracking_camera


def playback_frames(clip: Clip, loops: int = 1, width: int = 320, height: int = 240) -> list[np.ndarray]:
    sim = HumanoidSim(floor_model())
    cam = tracking_camera(sim.model, width, height)
    frames = []
    n_loops = loops if clip.cyclic else 1
    for c in range(n_loops):
        for t in range(clip.num_frames):
            q = clip.qpos[t].copy()
            q[:3] += c * clip.cycle_displacement
            sim.set_state(q, clip.qvel[t])
            frames.append(cam.render(sim.data).copy())
    cam.close()
    return frames


def write_video(path: str | Path, frames: list[np.ndarray], fps: float) -> None:
    import imageio.v2 as imageio
    from hvc_core.io import atomic_path
    path = Path(path)
    with atomic_path(path) as tmp:
        with imageio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=8,
                                ffmpeg_log_level="error") as w:
            for f in frames:
                w.append_data(f)
