"""BVH motion-capture files: parser for any hierarchy and channel order, and forward kinematics.

The parser accepts CRLF and LF line endings, end sites, and joints with any subset of the
six position/rotation channels in any order. Every problem is reported as a `BvhError`
naming the file, the line and what was expected.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

_CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
# Larger values are corrupt, not motion (10 km in centimetres, thousands of turns in degrees),
# and would overflow the retargeting's squares into inf.
MAX_MAGNITUDE = 1e6
# Longer frames would have the 30 Hz resampling make up frames the file does not hold.
MAX_FRAME_TIME = 1.0


class BvhError(ValueError):
    """A BVH file that cannot be read; the message names file, line and expectation."""

    def __init__(self, path: str | Path, line: int | None, message: str):
        self.path, self.line = str(path), line
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


@dataclasses.dataclass
class BvhJoint:
    name: str
    parent: int  # index into Bvh.joints, -1 for the root
    offset: np.ndarray  # (3,) in file units, in the parent's frame
    channels: tuple[str, ...]  # e.g. ("Zrotation", "Yrotation", "Xrotation")
    channel_start: int  # column of this joint's first channel in a motion line
    end_site: np.ndarray | None = None  # offset of an End Site child, if any


@dataclasses.dataclass
class Bvh:
    path: str
    joints: list[BvhJoint]
    frame_time: float
    motion: np.ndarray  # (frames, channels) raw values, degrees for rotations

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def num_frames(self) -> int:
        return self.motion.shape[0]

    def index(self, name: str) -> int:
        return self.names.index(name)

    def local_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """Per frame and joint: local rotation matrices (T, J, 3, 3) and translations (T, J, 3)."""
        t_count = self.num_frames
        rots = np.empty((t_count, len(self.joints), 3, 3))
        trans = np.empty((t_count, len(self.joints), 3))
        for j, joint in enumerate(self.joints):
            trans[:, j] = joint.offset
            rot_axes = ""
            rot_cols = []
            for k, ch in enumerate(joint.channels):
                col = self.motion[:, joint.channel_start + k]
                if ch.endswith("position"):
                    trans[:, j, "XYZ".index(ch[0])] = col
                else:
                    rot_axes += ch[0]
                    rot_cols.append(col)
            if rot_axes:
                # BVH applies rotations in channel order about moving axes (intrinsic).
                angles = np.stack(rot_cols, axis=1)
                rots[:, j] = Rotation.from_euler(rot_axes.upper(), angles, degrees=True).as_matrix()
            else:
                rots[:, j] = np.eye(3)
        return rots, trans

    def forward_kinematics(self, offsets: np.ndarray | None = None) -> np.ndarray:
        """World positions of every joint, (T, J, 3), in file units and axes.

        `offsets` (J, 3) replaces the joints' rest offsets (used by per-segment scaling);
        position channels still override offset components as in the file.
        """
        rots, trans = self.local_transforms()
        if offsets is not None:
            for j, joint in enumerate(self.joints):
                pos_axes = [ "XYZ".index(c[0]) for c in joint.channels if c.endswith("position")]
                keep = trans[:, j, pos_axes].copy()
                trans[:, j] = offsets[j]
                trans[:, j, pos_axes] = keep
        t_count, j_count = trans.shape[:2]
        world_r = np.empty_like(rots)
        world_p = np.empty_like(trans)
        for j, joint in enumerate(self.joints):
            if joint.parent < 0:
                world_r[:, j] = rots[:, j]
                world_p[:, j] = trans[:, j]
            else:
                pr = world_r[:, joint.parent]
                world_p[:, j] = world_p[:, joint.parent] + np.einsum("tab,tb->ta", pr, trans[:, j])
                world_r[:, j] = pr @ rots[:, j]
        return world_p


class _Lines:
    """Line cursor over a text file that remembers 1-based line numbers."""

    def __init__(self, path: Path, text: str):
        self.path = path
        self.lines = text.splitlines()  # handles \r\n, \n and \r
        self.i = 0

    def next_tokens(self, expect: str) -> tuple[int, list[str]]:
        while self.i < len(self.lines):
            self.i += 1
            toks = self.lines[self.i - 1].split()
            if toks:
                return self.i, toks
        raise BvhError(self.path, len(self.lines), f"file ends early: expected {expect}")


def _floats(path, line_no, toks, n, what) -> np.ndarray:
    if len(toks) != n:
        raise BvhError(path, line_no, f"{what}: expected {n} numbers, got {len(toks)}")
    try:
        vals = np.array([float(t) for t in toks])
    except ValueError:
        bad = next(t for t in toks if not _is_float(t))
        raise BvhError(path, line_no, f"{what}: expected a number, got {bad!r}") from None
    if not np.all(np.isfinite(vals)):
        raise BvhError(path, line_no, f"{what}: expected finite numbers, got NaN or inf")
    if np.any(np.abs(vals) > MAX_MAGNITUDE):
        bad = toks[int(np.argmax(np.abs(vals)))]
        raise BvhError(path, line_no, f"{what}: expected numbers of magnitude at most {MAX_MAGNITUDE:g} "
                                      f"(file units or degrees), got {bad}")
    return vals


def _count(path, line_no, tok: str, what: str) -> int:
    """A count the file declares: ASCII digits only (str.isdigit also takes '²' and '３')."""
    if not (tok.isascii() and tok.isdigit()):
        raise BvhError(path, line_no, f"expected {what} as a whole number, got {tok!r}")
    return int(tok)


def _is_float(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def parse_bvh(path: str | Path) -> Bvh:
    """Read a BVH file. Raises BvhError (file, line, expectation) on any malformed content."""
    path = Path(path)
    if not path.is_file():
        raise BvhError(path, None, "file not found (expected a BVH file)")
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError as e:
        raise BvhError(path, None, f"not a text file ({e.reason})") from None
    cur = _Lines(path, text)
    line_no, toks = cur.next_tokens("HIERARCHY")
    if toks[0] != "HIERARCHY":
        raise BvhError(path, line_no, f"expected 'HIERARCHY', got {toks[0]!r}")
    joints: list[BvhJoint] = []
    n_channels = 0
    stack: list[int] = []  # joint indices whose braces are open; -2 marks an End Site
    line_no, toks = cur.next_tokens("ROOT")
    if toks[0] != "ROOT" or len(toks) < 2:
        raise BvhError(path, line_no, "expected 'ROOT <name>'")
    pending = (" ".join(toks[1:]), -1)
    while True:
        if pending is not None:
            name, parent = pending
            pending = None
            line_no, toks = cur.next_tokens("'{'")
            if toks != ["{"]:
                raise BvhError(path, line_no, f"expected '{{' after joint {name!r}")
            line_no, toks = cur.next_tokens("OFFSET")
            if toks[0] != "OFFSET":
                raise BvhError(path, line_no, f"expected 'OFFSET x y z' for joint {name!r}")
            offset = _floats(path, line_no, toks[1:], 3, f"OFFSET of {name!r}")
            line_no, toks = cur.next_tokens("CHANNELS")
            if toks[0] != "CHANNELS" or len(toks) < 2:
                raise BvhError(path, line_no, f"expected 'CHANNELS n ...' for joint {name!r}")
            count = _count(path, line_no, toks[1], f"the channel count of joint {name!r}")
            chans = tuple(toks[2:])
            if len(chans) != count or any(c not in _CHANNEL_NAMES for c in chans):
                raise BvhError(path, line_no, f"expected {count} channel names from {_CHANNEL_NAMES} for joint {name!r}")
            if name in (j.name for j in joints):
                raise BvhError(path, line_no, f"joint name {name!r} appears twice")
            joints.append(BvhJoint(name, parent, offset, chans, n_channels))
            n_channels += count
            stack.append(len(joints) - 1)
            continue
        line_no, toks = cur.next_tokens("'}' or JOINT")
        head = toks[0]
        if head == "JOINT" and len(toks) >= 2:
            pending = (" ".join(toks[1:]), stack[-1])
        elif head == "End" and len(toks) >= 2 and toks[1] == "Site":
            owner = stack[-1]
            line_no, toks = cur.next_tokens("'{'")
            if toks != ["{"]:
                raise BvhError(path, line_no, "expected '{' after End Site")
            line_no, toks = cur.next_tokens("OFFSET")
            if toks[0] != "OFFSET":
                raise BvhError(path, line_no, "expected 'OFFSET x y z' in End Site")
            joints[owner].end_site = _floats(path, line_no, toks[1:], 3, "End Site OFFSET")
            line_no, toks = cur.next_tokens("'}'")
            if toks != ["}"]:
                raise BvhError(path, line_no, "expected '}' closing End Site")
        elif head == "}":
            stack.pop()
            if not stack:
                break
        else:
            raise BvhError(path, line_no, f"expected 'JOINT', 'End Site' or '}}', got {head!r}")
    line_no, toks = cur.next_tokens("MOTION")
    if toks[0] != "MOTION":
        raise BvhError(path, line_no, f"expected 'MOTION', got {toks[0]!r}")
    frames_line, toks = cur.next_tokens("Frames:")
    if toks[0] != "Frames:" or len(toks) != 2:
        raise BvhError(path, frames_line, "expected 'Frames: <count>'")
    n_frames = _count(path, frames_line, toks[1], "the 'Frames:' count")
    line_no, toks = cur.next_tokens("Frame Time:")
    if toks[:2] != ["Frame", "Time:"] or len(toks) != 3:
        raise BvhError(path, line_no, "expected 'Frame Time: <seconds>'")
    frame_time = float(_floats(path, line_no, toks[2:], 1, "Frame Time")[0])
    if not 0 < frame_time <= MAX_FRAME_TIME:
        raise BvhError(path, line_no, f"expected a Frame Time above 0 and at most {MAX_FRAME_TIME:g} s, got {frame_time:g}")
    if n_frames == 0:
        raise BvhError(path, frames_line, "expected at least one frame")
    motion = _motion(cur, n_frames, frames_line, n_channels)
    return Bvh(str(path), joints, frame_time, motion)


def _motion(cur: _Lines, n_frames: int, frames_line: int, n_channels: int) -> np.ndarray:
    """The motion lines, (frames, channels). The declared count is checked against the lines
    the file holds before anything is read, and rows are kept as they are read, so memory is
    bounded by the file's content whatever its header claims."""
    held = sum(1 for line in cur.lines[cur.i:] if line.strip())
    if held < n_frames:
        raise BvhError(cur.path, len(cur.lines) + 1,
                       f"the header declares {n_frames} frames (line {frames_line}) but the file holds "
                       f"{held} motion line{'' if held == 1 else 's'} (truncated?)")
    rows = []
    for f in range(n_frames):
        line_no, toks = cur.next_tokens(f"motion line {f + 1} of {n_frames}")
        rows.append(_floats(cur.path, line_no, toks, n_channels, f"motion line {f + 1}"))
    return np.array(rows).reshape(n_frames, n_channels)
