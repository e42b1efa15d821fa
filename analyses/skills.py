"""Skill inspection: reference playback beside the physics rollout of the policy, per-term
tracking error over time, and the clip's retarget fit error."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch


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
    from hvc_core.skills.tracker import load_policy, make_env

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
