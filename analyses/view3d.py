"""3-D views of recorded episodes (open3d): the walker's path through the arena, and the
scene as the agent saw it — points lifted from the recorded egocentric depth with the
recorded camera intrinsics and pose, coloured by the frame's RGB or by a saliency map;
exported as .ply and rendered offscreen to PNG."""
from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

import numpy as np

from hvc_core.sim.render import depth_to_points


def step_points(record: dict, step: int, colour_by: np.ndarray | None = None, max_depth_fraction: float = 0.98):
    """World points (N, 3) and colours (N, 3) in [0, 1] of one recorded control step.
    Pixels at the far plane (nothing hit) are dropped. `colour_by`: a (64, 64) map in
    [0, 1] (e.g. saliency) coloured with the saliency colour map instead of the RGB."""
    st = record["steps"]
    if "depth" not in st:
        raise ValueError("record has no depth images (recorded on a task without vision?)")
    depth = st["depth"][step].astype(np.float64) / 1000.0
    intr = record["attrs"]["camera_intrinsics"]
    pts = depth_to_points(depth, intr, st["camera_pos"][step], st["camera_rot"][step])
    keep = (depth > 0).ravel() & (depth < max_depth_fraction * depth.max()).ravel()
    if colour_by is not None:
        from analyses.saliency import colourise
        cols = colourise(np.asarray(colour_by)).reshape(-1, 3) / 255.0
    else:
        cols = st["frame"][step].reshape(-1, 3) / 255.0
    return pts[keep], cols[keep]


def episode_cloud(record: dict, steps=None, maps: dict | None = None, every: int = 10):
    """Points of several steps merged (the arena seen along the episode); `maps`: step →
    (64, 64) saliency map, where given those steps are coloured by it."""
    n = len(record["steps"]["reward"])
    steps = range(0, n, every) if steps is None else steps
    P, C = [], []
    for t in steps:
        p, c = step_points(record, int(t), None if maps is None else maps.get(int(t)))
        P.append(p)
        C.append(c)
    return np.concatenate(P), np.concatenate(C)


def trajectory(record: dict) -> np.ndarray:
    """The root's world positions over the episode (T, 3)."""
    return record["steps"]["body_pos"][:, 0, :].astype(np.float64)


def write_ply(points: np.ndarray, colours: np.ndarray, path: str | Path) -> Path:
    import open3d as o3d
    from hvc_core.io import atomic_path
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
    pc.colors = o3d.utility.Vector3dVector(np.clip(np.asarray(colours, np.float64), 0, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path.with_suffix(".ply")) as tmp:  # the temporary name ends in .ply too
        if not o3d.io.write_point_cloud(str(tmp), pc):
            raise OSError(f"{path}: open3d could not write the point cloud")
    return path.with_suffix(".ply")


@contextlib.contextmanager
def _native_stdout_to_stderr():
    """open3d's renderer (Filament) prints from native code to the process's stdout; keep
    stdout for what the command prints (`--json`) by pointing file descriptor 1 at stderr."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def render_png(points: np.ndarray, colours: np.ndarray, path: str | Path, path_points: np.ndarray | None = None,
               width: int = 640, height: int = 480, eye=None, centre=None) -> Path:
    """Offscreen render (open3d, unlit points; the walker's path as a red line)."""
    with _native_stdout_to_stderr():
        return _render_png(points, colours, path, path_points, width, height, eye, centre)


def _render_png(points, colours, path, path_points, width, height, eye, centre) -> Path:
    import imageio.v2 as imageio
    import open3d as o3d
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    r = o3d.visualization.rendering.OffscreenRenderer(width, height)
    r.scene.set_background([0.12, 0.12, 0.14, 1.0])  # the arena is mostly white and grey
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
    pc.colors = o3d.utility.Vector3dVector(np.clip(np.asarray(colours, np.float64), 0, 1))
    mat = o3d.visualization.rendering.MaterialRecord()
    mat.shader, mat.point_size = "defaultUnlit", 3.0
    r.scene.add_geometry("points", pc, mat)
    if path_points is not None and len(path_points) > 1:
        ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(path_points),
                                  o3d.utility.Vector2iVector([[i, i + 1] for i in range(len(path_points) - 1)]))
        ls.colors = o3d.utility.Vector3dVector(np.tile([[0.9, 0.1, 0.1]], (len(path_points) - 1, 1)))
        lmat = o3d.visualization.rendering.MaterialRecord()
        lmat.shader, lmat.line_width = "unlitLine", 3.0
        r.scene.add_geometry("path", ls, lmat)
    allp = np.concatenate([points, path_points]) if path_points is not None else points
    centre = allp.mean(0) if centre is None else np.asarray(centre)
    span = float(np.ptp(allp, axis=0).max()) or 1.0
    eye = centre + np.array([-0.9, -0.9, 0.8]) * span if eye is None else np.asarray(eye)
    r.setup_camera(60.0, centre, eye, [0.0, 0.0, 1.0])
    img = np.asarray(r.render_to_image())
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(path, img)
    return path
