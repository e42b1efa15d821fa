"""Recorded episodes for the dashboard and reports: listing the records of a run, and an
episode's video — the third-person view rendered from the recorded physics states (the
arena rebuilt from the record's seed) beside the recorded 64×64 egocentric frames."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np


def episode_index(run_dir: str | Path) -> list[dict]:
    """One row per recorded episode of a run: file, seed, return, length, measure."""
    from hvc_core.runs.records import list_records, read_record
    rows = []
    for p in list_records(run_dir):
        a = read_record(p)["attrs"]
        rows.append({"file": p.name, "path": str(p), "task": a["task"], "controller": a["controller"],
                     "seed": a["seed"], "return": a["return"], "length": a["length"],
                     a["measure_name"]: a["measure"]})
    return rows


def third_person_frames(record: dict, width: int = 192, height: int = 192, every: int = 1) -> list[np.ndarray]:
    """Third-person frames of every `every`-th step, from the recorded qpos, in the arena the
    record's seed lays out (checked to be the recorded start state)."""
    import mujoco
    from hvc_core.highlevel.controllers import body_of
    from hvc_core.sim.render import tracking_camera
    from hvc_core.tasks import TaskEnv, make_task
    a = record["attrs"]
    env = TaskEnv(make_task(a["task"]), body=body_of(a["controller"]), vision=False, seed=0)
    env.reset(int(a["seed"]))
    if not np.array_equal(env.data.qpos, record["initial"]["qpos"]):
        raise ValueError(f"episode seed {a['seed']}: the arena rebuilt from the seed does not start where the record "
                         "does (recorded with another hvc version?)")
    cam = tracking_camera(env.model, width, height)
    cam.camera.trackbodyid = env.sim.root_body
    if a["task"] in ("forage", "heterogeneous_forage"):
        cam.camera.distance, cam.camera.elevation = 3.5, -50.0
    frames = []
    qpos = record["steps"]["qpos"]
    for t in range(0, len(qpos), every):
        env.data.qpos[:] = qpos[t]
        mujoco.mj_forward(env.model, env.data)
        frames.append(cam.render(env.data).copy())
    cam.close()
    env.close()
    return frames


def episode_video(record: dict, out: str | Path | None = None, every: int = 1) -> bytes:
    """MP4 of an episode: third-person | egocentric (3× upscaled) where frames were recorded."""
    from hvc_core.mocap.playback import write_video
    third = third_person_frames(record, every=every)
    ego = record["steps"].get("frame")
    frames = []
    for i, f in enumerate(third):
        if ego is not None:
            e = np.kron(ego[i * every], np.ones((3, 3, 1), np.uint8))
            f = np.concatenate([f, e], axis=1)
        frames.append(f)
    with tempfile.TemporaryDirectory() as d:
        path = Path(out) if out is not None else Path(d) / "episode.mp4"
        write_video(path, frames, 1.0 / (0.03 * every))
        return path.read_bytes()
