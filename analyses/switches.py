"""Does a cold switch between control fragments survive? (the fragments controller, SPEC §5)

A switch source → dest is re-simulated on an empty floor (the go-to-target arena; its reward
is ignored): the humanoid starts in the reference state of the source fragment's clip at
the source's start frame (the clip library's clip at the control rate, as the skill and the
fragment keys see it), runs the source fragment, then the dest fragment, then dest's clip
on from there (its following fragments in order, looping a cyclic clip, stopping at the end
of any other) until `follow` control steps after the switch or a fall (the task env's
disallowed contact). `switch_survival` does this for every ordered pair of skills; the
diagonal (A → A) continues in A's clip (dest = the source's next fragment), the control."""
from __future__ import annotations

import functools
import tempfile
from pathlib import Path

import numpy as np

DEST_CHOICES = ("nearest", "random")
MARK_SOURCE, MARK_FOLLOW = (60, 110, 230), (235, 130, 30)  # bar on top of the video frames


def resolve_library(path: str | Path | None = None) -> Path:
    """The fragment library file, resolved as the fragments controller does (relative paths
    that do not exist here are taken relative to the repository)."""
    from hvc_core.highlevel.controllers import DEFAULT_FRAGMENTS, resolve_data_path
    p = resolve_data_path(path or DEFAULT_FRAGMENTS)
    if not p.is_file():
        raise FileNotFoundError(f"{path}: no such fragment library")
    return p


def check_fragment_id(library: dict, path: Path, i, what: str = "the") -> int:
    """A fragment id of the library, or a ValueError naming the file and the valid range."""
    n = len(library["fragments"])
    try:
        ok = float(i) == int(i) and 0 <= int(i) < n
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{what} fragment {i} is not in {path}: valid fragment ids are 0–{n - 1}")
    return int(i)


def switch_env(path: str | Path | None = None, seed: int = 0):
    """An empty-floor task env (go_to_target) driven by the fragments controller of a library."""
    from hvc_core.highlevel.controllers import make_controller
    from hvc_core.tasks import TaskEnv, make_task
    env = TaskEnv(make_task("go_to_target"), body="humanoid", vision=False, seed=seed)
    return make_controller("fragments", env, fragments=resolve_library(path))


def next_fragment(library: dict, i: int) -> int | None:
    """The fragment after `i` in its clip (same skill and copy, index + 1); a cyclic clip loops
    to its first fragment, any other clip ends (None)."""
    frags = library["fragments"]
    f = frags[i]
    same = {g["index"]: p for p, g in enumerate(frags)
            if g["skill"] == f["skill"] and g.get("copy", 0) == f.get("copy", 0)}
    if f["index"] + 1 in same:
        return same[f["index"] + 1]
    return same[min(same)] if _cyclic(f["clip"]) else None


@functools.lru_cache(maxsize=None)
def _cyclic(clip: str) -> bool:
    from hvc_core.mocap.clip_library import DEFAULT_LIBRARY, load_library
    return bool(load_library(DEFAULT_LIBRARY)[clip].cyclic)


def place_reference(ctrl, fragment: dict) -> dict:
    """Put the humanoid of a reset env in the reference state (pose and velocity) of the
    fragment's clip at its start frame, at the origin facing the upright heading."""
    env = ctrl.env
    clip = ctrl.skills[fragment["skill"]].clip  # the clip library's clip at the control rate
    k = int(fragment["start_frame"])
    h = env.sim.humanoid
    qpos, qvel = env.model.qpos0.copy(), np.zeros(env.model.nv)
    qpos[h.root_qpos], qvel[h.root_qvel] = clip.qpos[k, :7], clip.qvel[k, :6]
    qpos[h.joint_qpos], qvel[h.joint_qvel] = clip.qpos[k, 7:], clip.qvel[k, 6:]
    qpos, qvel = env.starts.placed(env.model, env.sim, qpos, qvel, np.zeros(3), None)
    env.sim.set_state(qpos, qvel)
    env.task.initialize_episode(env.data)
    env.steps = 0
    ctrl.last_observation = env.observation()
    return ctrl.last_observation


def run_switch(ctrl, source: int, dest: int, follow: int = 30, seed: int = 0, frames: bool = False) -> dict:
    """One switch on a ready controller (see the module docstring); `simulate_switch` builds it."""
    lib = ctrl.library
    src, dst = (check_fragment_id(lib, ctrl.path, i, w) for i, w in ((source, "source"), (dest, "dest")))
    ctrl.env.reset(seed)
    place_reference(ctrl, lib["fragments"][src])
    env, root = ctrl.env, ctrl.env.sim.root_body
    cam = None
    if frames:
        from hvc_core.sim.render import tracking_camera
        cam = tracking_camera(env.model, 192, 192)
        cam.camera.trackbodyid = root
    snap = lambda: (float(env.data.xpos[root][2]), None if cam is None else cam.render(env.data).copy())  # noqa: E731
    before, qpos0, qvel0 = [snap()], env.data.qpos.copy(), env.data.qvel.copy()
    ctrl.snapshot = snap
    try:
        d = ctrl.step(src)
        before += d.snapshots
        fell, after, frag = d.terminated, [], dst
        while not fell and len(after) < follow and frag is not None:
            d = ctrl.step(frag)
            room = follow - len(after)
            after += d.snapshots[:room]
            fell = d.terminated and d.steps <= room  # a fall past the `follow` window does not count
            frag = next_fragment(lib, frag)
    finally:
        ctrl.snapshot = None
        if cam is not None:
            cam.close()
    ended = ("fell_before_switch" if not after else "fell") if fell else \
        ("follow" if len(after) >= follow else "clip_end")
    f_s, f_d = lib["fragments"][src], lib["fragments"][dst]
    out = {"source": src, "dest": dst, "follow": follow, "seed": seed,
           "source_skill": f_s["skill"], "source_clip": f_s["clip"], "source_phase": float(f_s["tau_start"]),
           "dest_skill": f_d["skill"], "dest_clip": f_d["clip"], "dest_phase": float(f_d["tau_start"]),
           "steps": len(after), "fell": bool(fell), "ended": ended,
           "root_height": [h for h, _ in before + after], "initial_qpos": qpos0,
           "initial_qvel": qvel0}
    if frames:
        out["frames"] = ([_marked(img, MARK_SOURCE) for _, img in before]
                         + [_marked(img, MARK_FOLLOW) for _, img in after])
    return out


def _marked(img: np.ndarray, colour) -> np.ndarray:
    img[:6] = colour
    return img


def simulate_switch(library_path: str | Path | None, source: int, dest: int, follow: int = 30, seed: int = 0,
                    frames: bool = False) -> dict:
    """Re-simulate one cold switch source → dest from the source's reference state: steps
    survived after the switch (≤ follow), whether it fell, the root height after every control
    step, and with `frames` third-person RGB frames (a bar on top: blue source, orange after).
    The roll-out is deterministic (the skills' mean actions); `seed` only lays out the arena's
    target, which nothing here uses."""
    from hvc_core.skills.fragments import load_fragments
    path = resolve_library(library_path)
    lib = load_fragments(path)
    for i, w in ((source, "source"), (dest, "dest")):
        check_fragment_id(lib, path, i, w)
    ctrl = switch_env(path, seed)
    try:
        return run_switch(ctrl, source, dest, follow, seed, frames)
    finally:
        ctrl.env.close()


def switch_video(result: dict, out: str | Path | None = None) -> bytes:
    """MP4 (bytes; also written to `out` when given) of a `simulate_switch(..., frames=True)`."""
    from hvc_core.mocap.playback import write_video
    from hvc_core.sim.humanoid import CONTROL_TIMESTEP
    with tempfile.TemporaryDirectory() as d:
        path = Path(out) if out is not None else Path(d) / "switch.mp4"
        write_video(path, result["frames"], 1.0 / CONTROL_TIMESTEP)
        return path.read_bytes()


def key_scale(library: dict) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of all the library's keys (start and end, per feature)."""
    keys = np.array([f[k] for f in library["fragments"] for k in ("start_key", "end_key")], float)
    std = keys.std(0)
    return keys.mean(0), np.where(std > 1e-8, std, 1.0)


def pick_dest(library: dict, source: int, skill: str, how: str, rng: np.random.Generator) -> int | None:
    """The dest fragment of `skill` after `source`: the source's next fragment when it is the
    source's own skill; else the one whose standardised start key is nearest the source's end
    key (`nearest`) or a uniform draw (`random`)."""
    frags = library["fragments"]
    if frags[source]["skill"] == skill:
        return next_fragment(library, source)
    cands = [p for p, f in enumerate(frags) if f["skill"] == skill]
    if how == "random":
        return int(cands[rng.integers(len(cands))])
    mean, std = key_scale(library)
    end = (np.asarray(frags[source]["end_key"]) - mean) / std
    starts = (np.array([frags[p]["start_key"] for p in cands]) - mean) / std
    return int(cands[int(np.argmin(np.linalg.norm(starts - end, axis=1)))])


def spread_sources(cands: list[int], trials: int, rng: np.random.Generator) -> list[int]:
    """`trials` fragments evenly spread over `cands` (in clip order): one uniform draw from
    each of `trials` equal strata."""
    edges = np.linspace(0, len(cands), trials + 1)
    return [int(cands[min(int(edges[t] + rng.random() * (edges[t + 1] - edges[t])), len(cands) - 1)])
            for t in range(trials)]


def switch_survival(library_path: str | Path | None, trials: int = 8, follow: int = 30, seed: int = 0,
                    dest: str = "nearest", progress=None) -> dict:
    """Survival of cold switches by ordered skill pair (A, B): `trials` sources of A spread over
    its fragments, dest in B by `pick_dest`. Matrices (rows = source skill, columns = dest
    skill): `survival`, the fraction that did not fall within `follow` steps; `completed`, the
    fraction that ran all `follow` steps (survival less those whose non-cyclic dest clip ended
    first, `clip_end`); `mean_steps` survived. Per-trial rows; provenance."""
    from hvc_core.skills.fragments import load_fragments
    if dest not in DEST_CHOICES:
        raise ValueError(f"dest {dest!r}: unknown (valid: {', '.join(DEST_CHOICES)})")
    if trials < 1 or follow < 1:
        raise ValueError(f"trials and follow must be ≥ 1, got {trials}, {follow}")
    path = resolve_library(library_path)
    lib = load_fragments(path)
    frags = lib["fragments"]
    skills = [r["skill"] for r in lib["skills"]]
    rng, rng_dest = np.random.default_rng(seed), np.random.default_rng([seed, 1])  # same sources for either dest
    ctrl = switch_env(path, seed)
    shape = (len(skills), len(skills))
    survived, completed, steps, clip_end = (np.zeros(shape) for _ in range(4))
    rows, done, total = [], 0, len(skills) ** 2 * trials
    try:
        for a, A in enumerate(skills):
            own = sorted((p for p, f in enumerate(frags) if f["skill"] == A and f.get("copy", 0) == 0),
                         key=lambda p: frags[p]["index"])
            for b, B in enumerate(skills):
                cands = [p for p in own if A != B or next_fragment(lib, p) is not None]
                for s in spread_sources(cands, trials, rng):
                    d = pick_dest(lib, s, B, dest, rng_dest)
                    r = run_switch(ctrl, s, d, follow, seed)
                    rows.append({k: r[k] for k in ("source", "dest", "source_skill", "dest_skill", "steps", "fell",
                                                   "ended")})
                    survived[a, b] += not r["fell"]
                    completed[a, b] += r["ended"] == "follow"
                    steps[a, b] += r["steps"]
                    clip_end[a, b] += r["ended"] == "clip_end"
                    done += 1
                    if progress is not None:
                        progress(done, total)
    finally:
        ctrl.env.close()
    return {"skills": skills, "rows": skills, "cols": skills, "survival": survived / trials,
            "completed": completed / trials, "mean_steps": steps / trials, "clip_end": clip_end / trials,
            "trials": rows,
            "provenance": provenance(path, lib, trials=trials, follow=follow, seed=seed, dest=dest)}


def provenance(path: Path, library: dict, **settings) -> dict:
    """Commit, the fragment library's and clip library's sha256, each skill checkpoint's
    sha256, and the settings (trials, follow, seed, dest)."""
    from analyses.records_io import git_commit
    from hvc_core.io import file_sha256
    from hvc_core.highlevel.controllers import resolve_data_path
    from hvc_core.highlevel.play import repo_relative
    from hvc_core.mocap.clip_library import DEFAULT_LIBRARY
    return {"commit": git_commit(), "fragments": repo_relative(path), "fragments_sha256": file_sha256(path),
            "clips": repo_relative(DEFAULT_LIBRARY), "clips_sha256": file_sha256(DEFAULT_LIBRARY),
            "skills": {r["skill"]: file_sha256(resolve_data_path(r["checkpoint"])) for r in library["skills"]},
            **settings}


POSE_FRAMES = ("start", "end")


def fragment_frame(fragment: dict, which: str, num_frames: int) -> int:
    """The clip frame (control rate) of a fragment's `start` (its start_frame) or `end`
    (start_frame + length, clamped to the clip's last frame)."""
    if which not in POSE_FRAMES:
        raise ValueError(f"which {which!r}: unknown (valid: {', '.join(POSE_FRAMES)})")
    k = int(fragment["start_frame"]) + (int(fragment["length"]) if which == "end" else 0)
    return max(0, min(k, int(num_frames) - 1))


def reference_pose_images(library_path: str | Path | None, fragment_id: int, which=POSE_FRAMES, size: int = 160,
                          ctrl=None) -> list[np.ndarray]:
    """Third-person RGB images ((size, size, 3) uint8, one per entry of `which`) of the
    humanoid in the reference pose of a fragment's clip (the clip library's clip at the
    control rate, placed as `place_reference` places a switch's start state: at the origin,
    facing the upright heading) at the fragment's start frame and at its end frame
    (`fragment_frame`). The state is only set (mj_forward), never stepped, so the end image of
    a fragment equals the start image of the next one in its clip. `ctrl`: a ready controller
    of the same library to reuse (else one is built and closed)."""
    from hvc_core.sim.render import tracking_camera
    from hvc_core.skills.fragments import load_fragments
    which = (which,) if isinstance(which, str) else tuple(which)
    for w in which:
        if w not in POSE_FRAMES:
            raise ValueError(f"which {w!r}: unknown (valid: {', '.join(POSE_FRAMES)})")
    path = resolve_library(library_path)
    lib = load_fragments(path)
    f = lib["fragments"][check_fragment_id(lib, path, fragment_id)]
    own = ctrl is None
    ctrl = switch_env(path) if own else ctrl
    cam = None
    try:
        env = ctrl.env
        env.reset(0)  # the same arena every time (its target is in view)
        clip = ctrl.skills[f["skill"]].clip
        cam = tracking_camera(env.model, size, size)
        cam.camera.trackbodyid = env.sim.root_body
        out = []
        for w in which:
            place_reference(ctrl, {**f, "start_frame": fragment_frame(f, w, clip.num_frames)})
            out.append(cam.render(env.data).copy())
        return out
    finally:
        if cam is not None:
            cam.close()
        if own:
            ctrl.env.close()


def selected_transition(event, param: str = "transition") -> tuple[int, int] | None:
    """(source, dest) fragment ids of the cell picked in a transition heatmap: `event` is
    what `st.altair_chart(..., on_select="rerun")` returns, whose `selection[param]` of a
    point selection over the fields `source` and `dest` is a list of the picked data points
    ({"source": 3, "dest": 7}); None when nothing (or a point without both ids) is picked.
    With several points (shift-click), the last."""
    try:
        points = (event or {}).get("selection", {}).get(param) or []
    except AttributeError:
        return None
    for p in reversed(list(points)):
        try:
            return int(p["source"]), int(p["dest"])
        except (KeyError, TypeError, ValueError):
            continue
    return None
