"""Skill inspection: reference playback beside the physics rollout of the policy, per-term
tracking error over time, and the clip's retarget fit error."""
from __future__ import annotations

import hashlib
import os
import pickle
import tempfile
from pathlib import Path

import numpy as np
import torch


DEFAULT_SKILL = "zoo/run"  # what the Skills page opens on (and `hvc demo` renders ahead)


def available_skills(runs_dir: str | Path | None = None) -> dict[str, Path]:
    """Shipped zoo skills and single-clip skill runs with checkpoints: name → checkpoint."""
    from hvc_core.runs.checkpoint import list_checkpoints
    from hvc_core.skills.zoo import zoo_entries
    out = {f"zoo/{name}": path for name, path in zoo_entries()}
    if runs_dir is not None and Path(runs_dir).is_dir():
        for p in sorted(Path(runs_dir).iterdir()):
            ck = list_checkpoints(p) if p.is_dir() else []
            if ck:
                out[f"runs/{p.name}"] = ck[-1]
    return out


def rollout(checkpoint: str | Path, start_frame: int = 0, max_steps: int = 200, width: int = 240,
            height: int = 176, render: bool = True) -> dict:
    """Run the skill's policy (mean action) from a reference start; render the physics and
    the kinematic reference side by side; log the energy terms per step."""
    from hvc_core.sim.render import tracking_camera
    from hvc_core.skills.build import load_policy, make_env

    policy, cfg = load_policy(checkpoint)
    env = make_env(cfg, "all")
    obs = env.reset(start_frame=min(start_frame, env.num_start_frames - 1))
    cam = tracking_camera(env.sim.model, width, height) if render else None
    from hvc_core.sim.physics import HumanoidSim
    ref_sim = HumanoidSim(env.sim.model)
    ref_cam = tracking_camera(env.sim.model, width, height) if render else None
    physics_frames, reference_frames, energies, rewards = [], [], [], []
    for t in range(max_steps):
        if render:
            physics_frames.append(cam.render(env.sim.data).copy())
            ref_sim.set_state(env.reference_qpos(env.frame))
            reference_frames.append(ref_cam.render(ref_sim.data).copy())
        with torch.no_grad():
            a = policy(torch.as_tensor(obs)).numpy()
        res = env.step(a)
        energies.append(res.energies)
        rewards.append(res.reward)
        obs = res.observation
        if res.done:
            break
    if render:
        cam.close()
        ref_cam.close()
    return {"config": cfg, "clip": env.clip, "physics_frames": physics_frames, "reference_frames": reference_frames,
            "energies": energies, "rewards": rewards, "steps": len(rewards), "budget": env.episode_budget,
            "fell": bool(res.terminated)}


def video_bytes(frames: list[np.ndarray], fps: float) -> bytes:
    """MP4 (H.264) of frames, as bytes for a web page."""
    from hvc_core.mocap.playback import write_video
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "v.mp4"
        write_video(path, frames, fps)
        return path.read_bytes()


def cache_dir() -> Path:
    """Where rendered skill views are kept between sessions: $HVC_CACHE_DIR or ~/.cache/hvc."""
    return Path(os.environ.get("HVC_CACHE_DIR", Path.home() / ".cache" / "hvc"))


def skill_view(checkpoint: str | Path, start_frame: int = 0, max_steps: int = 120,
               cache: str | Path | None = None) -> dict:
    """What the Skills page shows for one skill and start frame: the reference and physics
    videos (MP4 bytes), per-step energies and rewards, the clip's summary and fit error per
    frame. Kept on disk under `cache` (default `cache_dir()`), keyed by the checkpoint's path,
    size and modification time, so a view rendered once, or by `hvc demo`, opens at once."""
    from analyses.catalog import stamp
    from hvc_core.io import atomic_path
    key = hashlib.sha256(repr((stamp(checkpoint), int(start_frame), int(max_steps))).encode()).hexdigest()[:24]
    path = Path(cache if cache is not None else cache_dir()) / "skills" / f"{key}.pkl"
    if path.is_file():
        try:
            with open(path, "rb") as f:
                return pickle.load(f)
        except (OSError, EOFError, pickle.UnpicklingError):
            pass  # a damaged cache entry is rendered again
    r = rollout(checkpoint, start_frame, max_steps=max_steps)
    fps = r["clip"].frame_rate
    view = {"physics": video_bytes(r["physics_frames"], fps), "reference": video_bytes(r["reference_frames"], fps),
            "energies": r["energies"], "rewards": r["rewards"], "steps": r["steps"], "budget": r["budget"],
            "fell": r["fell"], "clip": r["clip"].summary(), "fit_per_frame": r["clip"].fit_error_per_frame,
            "config": r["config"]}
    try:
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            pickle.dump(view, f)
    except OSError:
        pass  # a read-only cache folder costs a re-render next time, nothing else
    return view
