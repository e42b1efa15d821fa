"""The structured low-level controllers (SPEC §5): steerable and switching.

Both are tracking environments whose episode reference is built at reset:
- Steerable: one run gait cycle, looped; at every cycle a random constant turn rate is
  drawn, and the reference heading rotates at that rate (root positions integrated from the
  rotated cycle displacement, root quaternion, velocities and gyro rotated consistently).
  The steering input u ∈ [−1.5, 1.5] (held for a cycle) is an extra policy input; the turn
  rate is u·`turn_rate_per_unit` rad/s.
- Switching: a Markov process over behaviours along a designed transition graph (a JSON
  file); each behaviour is a clip segment, cut to begin and end at similar points of the
  gait (paper §2.2: for every permitted transition a → b, the exit frame of a and entry
  frame of b whose poses match best, `transition_cut`, unless the graph file gives measured
  cuts, where the skills survive the switch, `hvc_core.skills.cuts`; a cyclic segment runs about one gait
  cycle from its entry to its exit), placed so that its start root pose continues the
  previous segment's end (position and heading), and a kinematic blend at the seam (8
  frames, longer where the root speed changes by more than 6 m/s² allows) carries root
  velocity, height, orientation and joint angles across (`blend_seam`: out of the previous
  segment's held last pose, or with the graph's "seam": "crossfade" out of its motion
  continued past the exit, so that a run keeps stepping while it fades out); velocities and
  posed features are then derived from the blended episode as for a clip. Switches happen
  at segment ends. A 1-of-k input names the current behaviour. Episodes start at a random
  frame of a random behaviour.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from hvc_core.io import read_json
from hvc_core.mocap.clip import finite_difference_qvel
from hvc_core.tracking.env import EpisodeReference, TrackingEnv, loop_clip, root_heading, rotate_reference

STEER_RANGE = 1.5
DEFAULT_TRANSITIONS = Path(__file__).resolve().parent.parent / "data" / "transitions.json"
CUT_WINDOW = 0.3  # share of a non-cyclic clip's frames within which it is entered / left
SEAMS = ("hold", "crossfade")  # the graph's 'seam': fade out of the held last pose, or of the motion going on
SEAM_TAIL = 40  # frames a segment is continued past its exit for a cross-fade (longer than any blend)


class SteerableEnv(TrackingEnv):
    num_inputs = 1

    def __init__(self, clip, config, seed: int = 0, turn_rate_per_unit: float = 0.5, **kw):
        if not clip.cyclic:
            raise ValueError(f"steerable controller needs a cyclic clip (gait cycle); {clip.id} is not cyclic")
        self.turn_rate_per_unit = turn_rate_per_unit
        super().__init__(clip, config, seed=seed, **kw)
        self.steering: np.ndarray = np.zeros(config.cycles_per_episode + 1)
        self.fixed_steering: float | None = None  # set by a high level or tests

    def episode_reference(self, start_frame: int) -> EpisodeReference:
        n = self.last_frame - start_frame + 1
        d = loop_clip(self.clip, start_frame, n)
        cycles = (np.arange(start_frame, start_frame + n)) // self._n
        n_cycles = int(cycles.max() - cycles.min()) + 1
        if self.fixed_steering is not None:
            u = np.full(n_cycles, float(self.fixed_steering))
        else:
            u = self.rng.uniform(-STEER_RANGE, STEER_RANGE, n_cycles)
        self.steering = u
        u_frame = u[cycles - cycles.min()]
        rate = u_frame * self.turn_rate_per_unit
        dt = 1.0 / self.clip.frame_rate
        yaw = np.concatenate([[0.0], np.cumsum(rate[:-1] * dt)])
        d = rotate_reference(d, yaw, d["qpos"][0, :3], d["qpos"][0, :3], yaw_rate=rate)
        return EpisodeReference(d["qpos"], d["qvel"], d["end_effectors"], d["gyro"], d["body_vel"], d["phase"],
                                (u_frame / STEER_RANGE)[:, None])


def load_transitions(path: str | Path) -> dict:
    """Read and check a transition-graph file: behaviours → clip ids, and transition weights.
    A file with a 'base' field (a graph file's path, relative to this one) is that graph with
    this file's other top-level fields put in place of its own."""
    g = read_json(path, "transition-graph file")
    if "base" in g:
        base = Path(path).parent / str(g.pop("base"))
        if base.resolve() == Path(path).resolve():
            raise ValueError(f"{path}: field 'base' names the file itself")
        g = {**load_transitions(base), **g}
    for key in ("behaviours", "transitions"):
        if key not in g:
            raise ValueError(f"{path}: missing field {key!r}")
    names = list(g["behaviours"])
    for a, row in g["transitions"].items():
        if a not in names or any(b not in names for b in row):
            raise ValueError(f"{path}: field 'transitions.{a}' names behaviours outside {names}")
        if not row or min(row.values()) < 0 or sum(row.values()) <= 0:
            raise ValueError(f"{path}: field 'transitions.{a}' must have non-negative weights with a positive sum")
    for key, cut in g.get("cuts", {}).items():
        a, _, b = key.partition("->")
        if g["transitions"].get(a, {}).get(b, 0) <= 0:
            raise ValueError(f"{path}: field 'cuts.{key}' names no permitted transition 'a->b' of 'transitions'")
        if not all(isinstance(cut.get(k), int) and cut[k] >= 0 for k in ("exit", "entry")):
            raise ValueError(f"{path}: field 'cuts.{key}' needs non-negative integer 'exit' and 'entry' frames")
    if g.get("seam", "hold") not in SEAMS:
        raise ValueError(f"{path}: field 'seam' must be one of {SEAMS}, got {g['seam']!r}")
    w = g.get("cut_window", CUT_WINDOW)
    if not isinstance(w, (int, float)) or not 0.0 < w <= 0.5:
        raise ValueError(f"{path}: field 'cut_window' must be a number in (0, 0.5], got {w!r}")
    return g


def behaviour_mismatch(transitions_a: str, transitions_b: str) -> str:
    """'' when two graph files (either '' for the shipped one) name the same behaviours, with
    the same clips, in the same order, so a switching policy's 1-of-k input means the same in
    both; else what differs."""
    a, b = (load_transitions(t or DEFAULT_TRANSITIONS)["behaviours"] for t in (transitions_a, transitions_b))
    return "" if list(a.items()) == list(b.items()) else f"behaviours {a} against {b}"


def gait_pose(clip, frames) -> np.ndarray:
    """What two poses are compared on to find similar gait points: joint angles and joint
    velocities (scaled by 0.1 s, so 1 rad/s weighs as 0.1 rad), which tell the phase of a
    gait (which leg swings, and which way) where angles alone can look alike."""
    return np.concatenate([clip.qpos[frames, 7:], 0.1 * clip.qvel[frames, 6:]], axis=-1)


def segment_steps(clip, entry: int, exit_: int) -> int:
    """Steps of a segment of a clip from frame `entry` to its exit frame: for a cyclic clip the
    way round the cycle, at least half a cycle; for a non-cyclic one up to `exit_`, or to the
    clip end when the entry lies past it."""
    n = clip.num_frames
    if clip.cyclic:
        steps = (exit_ - entry) % n
        return steps + n if steps < n // 2 else steps
    return exit_ - entry if exit_ > entry else n - 1 - entry


def cut_frames(clip, exit_: bool, window: float = CUT_WINDOW) -> np.ndarray:
    """Candidate exit (or entry) frames of a clip: any frame of a cycle; else its last (first)
    `window` share of frames."""
    if clip.cyclic:
        return np.arange(clip.num_frames)
    w = max(1, int(round(window * (clip.num_frames - 1))))
    return np.arange(clip.num_frames - 1 - w, clip.num_frames) if exit_ else np.arange(0, w + 1)


def transition_cut(a, b, same: bool = False, window: float = CUT_WINDOW) -> tuple[int, int, float]:
    """(exit frame of clip a, entry frame of clip b, pose distance) of the best-matching pair.
    A cyclic clip may be left or entered at any frame of its cycle; a non-cyclic one is left
    within its last `window` and entered within its first `window` (of its frames), so each
    segment keeps most of its clip. A cyclic clip continuing itself (`same`) keeps its loop:
    (0, 0). The distance is the mean absolute difference of `gait_pose`."""
    if same and a.cyclic:
        return 0, 0, 0.0
    xs, es = cut_frames(a, True, window), cut_frames(b, False, window)
    d = np.abs(gait_pose(a, xs)[:, None, :] - gait_pose(b, es)[None, :, :]).mean(-1)
    i, j = np.unravel_index(int(np.argmin(d)), d.shape)
    return int(xs[i]), int(es[j]), float(d[i, j])


class SwitchingEnv(TrackingEnv):
    """A tracking env over a sequence of behaviour segments; `clip` is the first behaviour's."""

    def __init__(self, clips: dict, graph: dict, config, seed: int = 0, segments_per_episode: int = 6,
                 blend_frames: int = 8, max_accel: float = 6.0, **kw):
        self.graph = graph
        self.behaviours = list(graph["behaviours"])
        self.num_inputs = len(self.behaviours)
        self.segments_per_episode = segments_per_episode
        self.blend_frames = blend_frames
        self.max_accel = max_accel  # m/s²: longest root speed change per second a seam may ask for
        self.seam = graph.get("seam", "hold")  # what the blend fades out of (`blend_seam`)
        first = clips[graph["behaviours"][self.behaviours[0]]]
        super().__init__(first, config, seed=seed, start_frames=[0], **kw)
        rate = self.clip.frame_rate
        self.segments = {}
        for b, cid in graph["behaviours"].items():
            c = clips[cid]
            c = c if abs(c.frame_rate - rate) < 1e-9 else c.resampled(rate, self.poser)
            self.segments[b] = c
        window = float(graph.get("cut_window", CUT_WINDOW))
        measured = graph.get("cuts", {})
        self.cuts = {}
        for a, row in graph["transitions"].items():
            for b, w in row.items():
                if w <= 0:
                    continue
                m = measured.get(f"{a}->{b}")
                if m is None:
                    self.cuts[(a, b)] = transition_cut(self.segments[a], self.segments[b], a == b, window)
                    continue
                na, nb = self.segments[a].num_frames, self.segments[b].num_frames
                if not (0 <= m["exit"] < na and 0 <= m["entry"] < nb):
                    raise ValueError(f"transition graph: field 'cuts.{a}->{b}' (exit {m['exit']}, entry "
                                     f"{m['entry']}) must lie within clips of {na} and {nb} frames")
                self.cuts[(a, b)] = (int(m["exit"]), int(m["entry"]), float(m.get("pose_distance", 0.0)))
        self.start_frames = np.arange(self.num_start_frames)
        self.sequence: list[str] = []
        self.seams: list[tuple[int, str, str]] = []  # (episode step, from, to) of the last reset

    def seam_frames(self, prev: np.ndarray, nxt: np.ndarray) -> int:
        """Blend length at a seam: `blend_frames`, or longer where the root speed changes by
        more than `max_accel` allows in that time (e.g. from a run into a stand)."""
        rate = self.clip.frame_rate
        dv = abs(np.linalg.norm(prev[-1, :2] - prev[-2, :2]) - np.linalg.norm(nxt[1, :2] - nxt[0, :2])) * rate
        return max(self.blend_frames, int(np.ceil(dv / self.max_accel * rate)))

    def _segment_starts(self) -> np.ndarray:
        """For each behaviour (in order), the first start frame that begins in it."""
        n = [self._startable(b) for b in self.behaviours]
        return np.r_[0, np.cumsum(n)[:-1]]

    def _startable(self, b: str) -> int:
        clip = self.segments[b]
        return clip.num_frames if clip.cyclic else clip.num_frames - 1

    @property
    def num_start_frames(self) -> int:
        """Episodes start at any frame of any behaviour (paper §2.2: "randomly starting in a
        pose sampled from a random mocap clip"); start frames number them behaviour by
        behaviour."""
        return int(sum(self._startable(b) for b in self.behaviours))

    def start_of(self, start_frame: int) -> tuple[str, int]:
        """The behaviour and its frame that a start frame names."""
        starts = self._segment_starts()
        i = int(np.searchsorted(starts, start_frame, side="right")) - 1
        return self.behaviours[i], int(start_frame - starts[i])

    @property
    def last_frame(self) -> int:
        """A bound on an episode's frames (a cyclic segment lasts under 1.5 cycles)."""
        return 2 * max(self.segments[b].num_frames for b in self.behaviours) * self.segments_per_episode

    def segment_frames(self, b: str, entry: int, exit_: int) -> int:
        """Steps of a segment of behaviour b from `entry` to `exit_` (`segment_steps`)."""
        return segment_steps(self.segments[b], entry, exit_)

    def _next(self, b: str) -> str:
        row = self.graph["transitions"][b]
        names, w = list(row), np.array(list(row.values()), float)
        return str(self.rng.choice(names, p=w / w.sum()))

    def episode_reference(self, start_frame: int) -> EpisodeReference:
        b, entry = self.start_of(start_frame)
        parts, seq, seams, t = [], [], [], 0
        prev = tail = None  # the previous segment's poses, and its motion past its exit
        for s in range(self.segments_per_episode):
            seq.append(b)
            nxt = self._next(b)
            exit_, next_entry, _ = self.cuts[(b, nxt)]
            steps = self.segment_frames(b, entry, exit_)
            clip = self.segments[b]
            more = 0 if self.seam == "hold" else (SEAM_TAIL if clip.cyclic else
                                                  min(SEAM_TAIL, clip.num_frames - 1 - (entry + steps)))
            d = loop_clip(clip, entry, steps + 1 + more)  # with its continuation past the exit
            d["blended"] = np.zeros(len(d["qpos"]), bool)
            if prev is not None:
                dyaw = root_heading(prev[-1, 3:7]) - root_heading(d["qpos"][0, 3:7])
                target = np.r_[prev[-1, :2], d["qpos"][0, 2]]
                d = rotate_reference(d, np.full(len(d["qpos"]), dyaw), d["qpos"][0, :3], target)
                blend = self.seam_frames(prev[-2:], d["qpos"][:2])
                d["qpos"] = blend_seam(prev[-2:], d["qpos"], blend, tail)
                d["blended"][:blend] = True  # the blend and the frame before the seam change velocities
                parts[-1]["blended"][-1] = True
            tail = d["qpos"][steps:] if self.seam == "crossfade" else None
            d = {k: v[:steps + 1] for k, v in d.items()}
            one_hot = np.zeros((len(d["qpos"]), len(self.behaviours)))
            one_hot[:, self.behaviours.index(b)] = 1.0
            d["inputs"] = one_hot
            # the last frame of a segment is the first of the next: keep it only at the end
            keep = slice(0, len(d["qpos"]) - 1) if s < self.segments_per_episode - 1 else slice(None)
            parts.append({k: v[keep] for k, v in d.items() if k != "k"})
            prev = d["qpos"]
            t += steps
            if s < self.segments_per_episode - 1:
                seams.append((t, b, nxt))
            b, entry = nxt, next_entry
        self.sequence, self.seams = seq, seams
        cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        # around seams, velocities are re-derived from the blended poses (central differences,
        # as for a clip, SPEC §2); the posed features are re-derived everywhere
        qvel, fd = cat["qvel"].copy(), cat["blended"]
        qvel[fd] = finite_difference_qvel(self.sim.model, cat["qpos"], 1.0 / self.clip.frame_rate)[fd]
        f = self.poser.features(cat["qpos"], qvel)
        return EpisodeReference(cat["qpos"], qvel, f["end_effectors"], f["gyro"], f["body_vel"],
                                cat["phase"], cat["inputs"])

    def reference_dataset(self) -> tuple[np.ndarray, np.ndarray]:
        obs, act = [], []
        for f in self._segment_starts():  # one episode from the start of each behaviour
            self.reset(start_frame=int(f))
            for t in range(len(self.ref) - 1):
                self.sim.set_state(self.ref.qpos[t], self.ref.qvel[t])
                self.frame = self.start_frame + t
                obs.append(self.observation())
                act.append(self.humanoid.pose_to_ctrl(self.ref.qpos[t + 1, self.humanoid.joint_qpos]))
        self.reset()
        return np.array(obs), np.array(act, np.float32)


def blend_seam(prev: np.ndarray, seg: np.ndarray, frames: int, tail: np.ndarray | None = None) -> np.ndarray:
    """Kinematic blend from the end of one segment into the next (whose first pose sits where
    `prev[-1]` is, same heading): over `frames` frames with weights w = i/(frames+1), the
    root's per-frame ground displacement goes from the previous motion's to the new
    segment's own, the root height and orientation (slerp) and the joint angles from the
    previous motion's poses to the new segment's. `prev` holds the last two poses before the
    seam. The previous motion is `tail`, the previous segment's own poses continued past the
    seam (tail[0] = prev[-1]; a cross-fade: a run keeps stepping while it fades out); without
    one, or past its end, it holds the pose of prev[-1] while moving on at its last ground
    displacement."""
    q = seg.copy()
    m = min(frames, len(q))
    w = (np.arange(m) + 1) / (m + 1)
    tail = _continued(prev[-2:], m + 2)[1:] if tail is None or len(tail) < 2 else _continued(tail, m + 1)
    steps = np.diff(seg[:, :2], axis=0)
    k = min(m, len(steps))
    tail_steps = np.diff(tail[:, :2], axis=0)
    steps[:k] = (1 - w[:k, None]) * tail_steps[:k] + w[:k, None] * steps[:k]
    q[1:, :2] = q[0, :2] + np.cumsum(steps, axis=0)
    q[:m, 2] = (1 - w) * tail[:m, 2] + w * seg[:m, 2]
    r_tail = Rotation.from_quat(tail[:m][:, [4, 5, 6, 3]])
    rel = (r_tail.inv() * Rotation.from_quat(seg[:m][:, [4, 5, 6, 3]])).as_rotvec()
    q[:m, 3:7] = (r_tail * Rotation.from_rotvec(rel * w[:, None])).as_quat()[:, [3, 0, 1, 2]]
    q[:m, 7:] = (1 - w[:, None]) * tail[:m, 7:] + w[:, None] * seg[:m, 7:]
    return q


def _continued(poses: np.ndarray, n: int) -> np.ndarray:
    """The first n of `poses` (at least two), continued past their end by holding the last
    pose while its root moves on by its last ground step."""
    extra = max(0, n - len(poses))
    held = np.repeat(poses[-1:], extra, axis=0)
    held[:, :2] = poses[-1, :2] + np.arange(1, extra + 1)[:, None] * (poses[-1, :2] - poses[-2, :2])
    return np.concatenate([poses, held])[:n]


def make_controller_env(cfg, lib: dict, seed: int):
    from hvc_core.skills.zoo import STANDARD_SKILLS
    if cfg.controller == "steerable":
        clip_id = cfg.clip or STANDARD_SKILLS["run"]
        return SteerableEnv(lib[clip_id], cfg.tracking, seed=seed)
    if cfg.controller == "switching":
        graph = load_transitions(cfg.transitions or DEFAULT_TRANSITIONS)
        missing = [c for c in graph["behaviours"].values() if c not in lib]
        if missing:
            raise KeyError(f"transition graph names clips {missing} that are not in the library")
        return SwitchingEnv(lib, graph, cfg.tracking, seed=seed)
    raise ValueError(f"unknown controller {cfg.controller!r}")
