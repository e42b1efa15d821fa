"""Control fragments (SPEC §5, cold switching): each single-clip policy cut at fixed times
into fragments of k control steps. Fragment j of clip c runs policy c with τ starting at
j·k/len and ticking for k steps. Each fragment carries feature keys of its nominal start
and end pose (root-frame velocity, orientation as the gravity direction in the root frame,
root-relative end-effector positions), measured by rolling the policy from the reference.
Redundant copies (`duplicate`) and extra skills are added without retraining."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from hvc_core.io import portable_path, read_json, write_json_atomic
from hvc_core.runs.checkpoint import resolve_checkpoint
from hvc_core.skills.build import load_policy, make_env

FORMAT = "hvc-fragments-v1"
KEY_SIZE = 3 + 3 + 12


def pose_key(env) -> np.ndarray:
    """Feature key of the current state: velocimeter, world z in root frame, end effectors."""
    d, h = env.sim.data, env.humanoid
    rot = d.xmat[h.root_body].reshape(3, 3)
    return np.concatenate([d.sensordata[h.sensor_velocimeter], rot[2], env.sim.end_effectors_egocentric().ravel()])


@dataclasses.dataclass
class Fragment:
    id: int
    skill: str  # skill name (zoo name or run folder name)
    clip: str
    index: int  # j: fragment j of the clip
    start_frame: int
    length: int
    tau_start: float
    tau_end: float
    start_key: list
    end_key: list
    copy: int = 0
    rollout_reward: float = 0.0  # mean tracking reward over the measuring roll-out


def build_fragments(skills: list[str | Path], length: int = 3, duplicate: int = 1) -> dict:
    """Cut every single-clip skill into fragments; returns the library as a plain dict."""
    if length < 1 or duplicate < 1:
        raise ValueError(f"length and duplicate must be ≥ 1, got {length}, {duplicate}")
    frags: list[Fragment] = []
    skill_rows = []
    for target in skills:
        ckpt = resolve_checkpoint(target)
        policy, cfg = load_policy(ckpt)
        if cfg["controller"] != "clip":
            raise ValueError(f"{ckpt}: fragments are cut from single-clip skills, this is a {cfg['controller']!r} controller")
        env = make_env(cfg, "all")
        env.start_frames = np.arange(env.num_start_frames)
        name = Path(target).stem if Path(target).is_file() else Path(target).name
        n_steps = env.clip.num_frames if env.clip.cyclic else env.clip.num_frames - 1
        count = n_steps // length
        skill_rows.append({"skill": name, "clip": cfg["clip"], "checkpoint": portable_path(ckpt), "fragments": count})
        for j in range(count):
            obs = env.reset(start_frame=j * length)
            start_key = pose_key(env)
            rewards = []
            for _ in range(length):
                with torch.no_grad():
                    a = policy(torch.as_tensor(obs)).numpy()
                res = env.step(a)
                rewards.append(res.reward)
                obs = res.observation
                if res.done:
                    break
            end_key = pose_key(env)
            for c in range(duplicate):
                frags.append(Fragment(len(frags), name, cfg["clip"], j, j * length, length,
                                      j * length / n_steps, (j + 1) * length / n_steps,
                                      start_key.round(5).tolist(), end_key.round(5).tolist(), c,
                                      float(np.mean(rewards))))
    return {"format": FORMAT, "length": length, "duplicate": duplicate, "key_size": KEY_SIZE,
            "skills": skill_rows, "fragments": [dataclasses.asdict(f) for f in frags]}


def save_fragments(path: str | Path, lib: dict) -> None:
    write_json_atomic(path, lib)


def load_fragments(path: str | Path) -> dict:
    """A fragment library file, its declared counts checked against what it holds."""
    lib = read_json(path, "fragment library")
    if not isinstance(lib, dict) or lib.get("format") != FORMAT:
        got = lib.get("format") if isinstance(lib, dict) else type(lib).__name__
        raise ValueError(f"{path}: field 'format' is {got!r}, expected {FORMAT!r}")
    check_fragment_counts(path, lib)
    return lib


def _whole(path, lib: dict, field: str) -> int:
    v = lib.get(field)
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise ValueError(f"{path}: field {field!r} is {v!r}, expected a whole number ≥ 1")
    return v


def check_fragment_counts(path, lib: dict) -> None:
    """Every count the file declares (fragment length, key size, copies, fragments per skill)
    must match its fragments, so nothing downstream sizes anything from a claim alone."""
    length, duplicate, key_size = (_whole(path, lib, f) for f in ("length", "duplicate", "key_size"))
    if key_size != KEY_SIZE:
        raise ValueError(f"{path}: field 'key_size' is {key_size}, expected {KEY_SIZE}")
    frags, skills = lib.get("fragments"), lib.get("skills")
    if not isinstance(frags, list) or not isinstance(skills, list):
        raise ValueError(f"{path}: expected lists 'fragments' and 'skills'")
    held: dict[str, int] = {}
    for i, f in enumerate(frags):
        ok = (isinstance(f, dict) and f.get("length") == length
              and all(isinstance(f.get(k), list) and len(f[k]) == key_size for k in ("start_key", "end_key")))
        if not ok:
            raise ValueError(f"{path}: fragment {i} does not have the declared length {length} and two keys of "
                             f"{key_size} numbers")
        held[str(f.get("skill"))] = held.get(str(f.get("skill")), 0) + 1
    names = set()
    for row in skills:
        name, declared = (row.get("skill"), row.get("fragments")) if isinstance(row, dict) else (None, None)
        names.add(str(name))
        if not isinstance(declared, int) or declared * duplicate != held.get(str(name), 0):
            raise ValueError(f"{path}: skill {name!r} declares {declared!r} fragments × {duplicate} copies, "
                             f"the file holds {held.get(str(name), 0)}")
    if set(held) - names:
        raise ValueError(f"{path}: fragments of skills {sorted(set(held) - names)} are not declared in 'skills'")


def fragment_counts(lib: dict) -> dict:
    per_clip: dict[str, int] = {}
    for f in lib["fragments"]:
        per_clip[f["clip"]] = per_clip.get(f["clip"], 0) + 1
    return {"per_clip": per_clip, "total": len(lib["fragments"]), "length": lib["length"],
            "duplicate": lib["duplicate"]}


def fragment_keys(lib: dict) -> tuple[np.ndarray, np.ndarray]:
    """(start keys, end keys) as arrays (n_fragments, KEY_SIZE)."""
    return (np.array([f["start_key"] for f in lib["fragments"]]), np.array([f["end_key"] for f in lib["fragments"]]))
