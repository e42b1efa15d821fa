"""Evaluation records (SPEC §9): one HDF5 file per episode, enough to re-run the agent on it.

Layout of `<run>/episodes/episode_<seed>.h5` (format `hvc-episode-v1`):

    attrs      format, task, controller, body, seed, checkpoint, checkpoint_sha256,
               fragments, fragments_sha256, camera_intrinsics (JSON), return, length,
               measure_name, measure, terminated, truncated
    initial/   qpos, qvel, act, ctrl — the physics state the episode started from
    layout     the episode's arena as MJCF XML, zlib-compressed bytes (the seed regenerates it too)
    steps/     one row per control step t:
               decision (bool), action (fragment id / behaviour / u / joint targets),
               reward, proprio (the agent's proprioceptive input), prev_reward,
               prev_action, h, c (the LSTM state before step t), qpos, qvel,
               body_pos (walker bodies, world frame), camera_pos, camera_rot,
               low_level_action; frame (uint8 64×64×3) and depth (uint16 millimetres)
               for the vision tasks, gzip-compressed
    decisions/ one row per decision: step, value, entropy, log_prob, and for the
               categorical heads probs; for the Gaussian ones mean, sigma, q; for the query
               head query, candidates, candidate_q, selected_key, q

Readers: `read_record(path)` → dict of arrays and attrs. Every count is checked against
the data (a record whose arrays disagree in length is refused with its path and field).
"""
from __future__ import annotations

import json
import zlib
from pathlib import Path

import h5py
import numpy as np

from hvc_core.io import atomic_path

FORMAT = "hvc-episode-v1"
_COMPRESSED = ("frame", "depth")


class RecordError(ValueError):
    pass


def write_record(path: str | Path, attrs: dict, initial: dict, layout: str, steps: dict, decisions: dict) -> Path:
    """Write one episode atomically (a crash leaves no partial file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            for k, v in attrs.items():
                f.attrs[k] = json.dumps(v) if isinstance(v, (dict, list)) else ("" if v is None else v)
            g = f.create_group("initial")
            for k, v in initial.items():
                g.create_dataset(k, data=np.asarray(v))
            f.create_dataset("layout", data=np.frombuffer(zlib.compress(layout.encode(), 6), np.uint8))
            for group, rows in (("steps", steps), ("decisions", decisions)):
                g = f.create_group(group)
                for k, v in rows.items():
                    v = np.asarray(v)
                    if k in _COMPRESSED:
                        g.create_dataset(k, data=v, compression="gzip", compression_opts=4, chunks=(1,) + v.shape[1:])
                    else:
                        g.create_dataset(k, data=v)
    return path


def read_record(path: str | Path) -> dict:
    """One episode record as {attrs, initial, layout, steps, decisions}; checked."""
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise RecordError(f"{path}: not a readable episode record ({e})") from None
    with f:
        if f.attrs.get("format") != FORMAT:
            raise RecordError(f"{path}: field 'format' is {f.attrs.get('format')!r}, expected {FORMAT!r}")
        attrs = {k: _attr(v) for k, v in f.attrs.items()}
        for g in ("initial", "steps", "decisions"):
            if g not in f:
                raise RecordError(f"{path}: missing group {g!r}")
        out = {"attrs": attrs, "initial": {k: f["initial"][k][()] for k in f["initial"]},
               "layout": _inflate(f["layout"][()].tobytes(), path),
               "steps": {k: f["steps"][k][()] for k in f["steps"]},
               "decisions": {k: f["decisions"][k][()] for k in f["decisions"]}}
    n = int(attrs.get("length", -1))
    for k, v in out["steps"].items():
        if len(v) != n:
            raise RecordError(f"{path}: steps/{k} has {len(v)} rows, the record's length is {n}")
    nd = int(out["steps"]["decision"].sum()) if "decision" in out["steps"] else 0
    for k, v in out["decisions"].items():
        if len(v) != nd:
            raise RecordError(f"{path}: decisions/{k} has {len(v)} rows, the record has {nd} decision steps")
    return out


MAX_LAYOUT_BYTES = 64 << 20  # an arena's MJCF is ~100 kB; a record may not ask for more than this


def _inflate(data: bytes, path) -> str:
    """The layout XML, decompressed to at most MAX_LAYOUT_BYTES (a damaged or hostile record
    cannot ask for unbounded memory)."""
    d = zlib.decompressobj()
    try:
        out = d.decompress(data, MAX_LAYOUT_BYTES)
    except zlib.error as e:
        raise RecordError(f"{path}: field 'layout' is not zlib data ({e})") from None
    if d.unconsumed_tail:
        raise RecordError(f"{path}: field 'layout' inflates past {MAX_LAYOUT_BYTES} bytes")
    return out.decode()


def _attr(v):
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, str) and v[:1] in "[{":
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v
    if isinstance(v, np.generic):
        return v.item()
    return v


def list_records(run_dir: str | Path) -> list[Path]:
    d = Path(run_dir) / "episodes"
    return sorted(d.glob("episode_*.h5")) if d.is_dir() else []
