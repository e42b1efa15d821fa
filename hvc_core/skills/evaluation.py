"""Evaluating a tracking skill on its held-out starts: fraction tracked, reward, energies by
body part, heading drift, and where a switching controller falls."""
from __future__ import annotations

import numpy as np
import torch

from hvc_core.skills.networks import GaussianPolicy
from hvc_core.tracking.reward import heading_error


def evaluate(policy: GaussianPolicy, env, episodes: int, deterministic: bool = True, record: bool = False) -> dict:
    """Mean fraction tracked, per-step reward and energies over held-out starts (spread
    evenly over the env's start frames; `start_frames` lists those used), with E_qvel split into the shares of the body parts
    (`energy_qvel_legs` …, summing to `energy_qvel`) and the mean joint speed |q_vel| of the
    walker and of its reference (`joint_speed`, `reference_joint_speed`: a walker that moves
    its joints faster than the reference shows it here), and `mean_reward_heading_aligned`: the
    same reward with the walker turned onto the reference's heading each step, i.e. what the
    unobservable heading drift (`heading_error`) costs. For an env with seams (the switching controller),
    also `segments`: for each way into a segment ("start->b" or "a->b"), how many segments
    were entered that way and how many of them ended in a fall, i.e. where it falls."""
    starts = list(env.start_frames)
    if episodes < len(starts):
        starts = [starts[(i * len(starts)) // episodes] for i in range(episodes)]
    fracs, rewards, lengths, energies, logs, headings, aligned = [], [], [], {}, [], [], []
    segments: dict[str, dict[str, int]] = {}
    parts = env.humanoid.joint_parts()
    qvel_parts = {p: [] for p in parts}  # each part's share of E_qvel (the shares sum to it)
    speeds, ref_speeds = [], []  # mean |joint velocity| of the walker and of its reference
    used = set()  # the start frames evaluated
    for i in range(episodes):
        obs = env.reset(start_frame=int(starts[i % len(starts)]))
        used.add(int(env.start_frame))
        ep_r, ep_aligned, n, budget = [], [], 0, env.episode_budget
        ep_log = {"start_frame": int(env.start_frame), "rewards": [], "energies": [], "qpos": []}
        while True:
            with torch.no_grad():
                o = torch.as_tensor(obs)
                a = policy(o) if deterministic else policy.sample(o)
            res = env.step(a.numpy())
            n += 1
            ep_r.append(res.reward)
            ref = env.reference_features(env.frame)
            headings.append(heading_error(env.sim.data.qpos[3:7], ref.root_quat))
            ep_aligned.append(env.heading_aligned_reward())
            qvel = env.sim.data.qvel[env.humanoid.joint_qvel]
            dv = np.abs(qvel - ref.joints_vel)
            speeds.append(np.abs(qvel).mean())
            ref_speeds.append(np.abs(ref.joints_vel).mean())
            for p, idx in parts.items():
                qvel_parts[p].append(dv[idx].sum() / len(dv))
            for k, v in res.energies.items():
                energies.setdefault(k, []).append(v)
            if record:
                ep_log["rewards"].append(res.reward)
                ep_log["energies"].append(res.energies)
                ep_log["qpos"].append(env.sim.data.qpos.tolist())
            obs = res.observation
            if res.done:
                break
        fracs.append(min(1.0, n / max(budget, 1)))
        if getattr(env, "seams", None) is not None:
            ways = [f"start->{env.sequence[0]}"] + [f"{a}->{b}" for t, a, b in env.seams if t < n]
            for w in ways:
                segments.setdefault(w, {"entered": 0, "fell": 0})["entered"] += 1
            segments[ways[-1]]["fell"] += int(res.terminated)
        rewards.append(float(np.mean(ep_r)))
        aligned.append(float(np.mean(ep_aligned)))
        lengths.append(n)
        logs.append(ep_log)
    out = {"episodes": episodes, "start_frames": sorted(used),
           "fraction_tracked": float(np.mean(fracs)), "mean_reward": float(np.mean(rewards)),
           "episode_length": float(np.mean(lengths)),
           **{f"energy_{k}": float(np.mean(v)) for k, v in energies.items()},
           **{f"energy_qvel_{p}": float(np.mean(v)) for p, v in qvel_parts.items()},
           "heading_error": float(np.mean(headings)), "mean_reward_heading_aligned": float(np.mean(aligned)),
           "joint_speed": float(np.mean(speeds)), "reference_joint_speed": float(np.mean(ref_speeds))}
    if segments:
        out["segments"] = dict(sorted(segments.items()))
    if record:
        out["logs"] = logs
    return out
