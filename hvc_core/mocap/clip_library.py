"""The clip library file (HDF5): one group per clip with its poses, velocities, derived
features, cycle information and fit error. Written atomically: a failed or interrupted
import leaves the previous file exactly as it was."""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from hvc_core.io import atomic_path
from hvc_core.mocap.clip import Clip

FORMAT = "hvc-clip-library"
VERSION = 1
DEFAULT_LIBRARY = Path(__file__).resolve().parent.parent / "data" / "clips.h5"


class LibraryError(ValueError):
    pass


def load_library(path: str | Path = DEFAULT_LIBRARY) -> dict[str, Clip]:
    """All clips of a library file, by id. A missing path gives an empty library."""
    path = Path(path)
    if not path.exists():
        return {}
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise LibraryError(f"{path}: not a readable HDF5 clip library ({e})") from None
    with f:
        if f.attrs.get("format") != FORMAT:
            raise LibraryError(f"{path}: attribute 'format' is {f.attrs.get('format')!r}, expected {FORMAT!r}")
        if int(f.attrs.get("version", -1)) != VERSION:
            raise LibraryError(f"{path}: version {f.attrs.get('version')} but this hvc reads version {VERSION}")
        clips = {}
        for cid, g in f["clips"].items():
            try:
                a = g.attrs
                clips[cid] = Clip(
                    id=cid, source=str(a["source"]), category=str(a["category"]),
                    frame_rate=float(a["frame_rate"]), qpos=g["qpos"][()].astype(np.float64),
                    qvel=g["qvel"][()].astype(np.float64), cyclic=bool(a["cyclic"]),
                    cycle_displacement=np.array(a["cycle_displacement"], dtype=np.float64),
                    source_frames=tuple(int(x) for x in a["source_frames"]),
                    fit_error_mean=float(a["fit_error_mean"]), fit_error_max=float(a["fit_error_max"]),
                    fit_error_per_frame=g["fit_error_per_frame"][()].astype(np.float64),
                    features={k: v[()].astype(np.float64) for k, v in g["features"].items()})
            except KeyError as e:
                raise LibraryError(f"{path}: clip {cid!r} lacks field {e}") from None
            _check_lengths(path, clips[cid])
        return clips


def _check_lengths(path: Path, clip: Clip) -> None:
    """Every per-frame array of a clip has one row per pose: a library that disagrees with
    itself is refused here, not met as an index error in training."""
    n = len(clip.qpos)
    arrays = {"qvel": clip.qvel, "fit_error_per_frame": clip.fit_error_per_frame,
              **{f"features/{k}": v for k, v in clip.features.items()}}
    bad = {k: len(v) for k, v in arrays.items() if len(v) != n}
    if n == 0 or bad:
        raise LibraryError(f"{path}: clip {clip.id!r} has {n} poses but per-frame fields of other lengths {bad}")


def save_library(path: str | Path, clips: dict[str, Clip]) -> None:
    """Write every clip to `path` atomically (float32 arrays, gzip)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"], f.attrs["version"] = FORMAT, VERSION
            root = f.create_group("clips")
            for cid in sorted(clips):
                c = clips[cid]
                g = root.create_group(cid)
                for k, v in (("source", c.source), ("category", c.category), ("frame_rate", c.frame_rate),
                             ("cyclic", c.cyclic), ("cycle_displacement", np.asarray(c.cycle_displacement)),
                             ("source_frames", np.asarray(c.source_frames)),
                             ("fit_error_mean", c.fit_error_mean), ("fit_error_max", c.fit_error_max)):
                    g.attrs[k] = v

                def put(grp, name, arr):
                    grp.create_dataset(name, data=np.asarray(arr, np.float32), compression="gzip",
                                       compression_opts=6, shuffle=True)
                # Poses keep float64: float32 would add ~1e-7 quaternion drift, harmless but
                # this keeps save/load an exact round trip.
                g.create_dataset("qpos", data=c.qpos, compression="gzip", shuffle=True)
                put(g, "qvel", c.qvel)
                put(g, "fit_error_per_frame", c.fit_error_per_frame if c.fit_error_per_frame is not None
                    else np.full(c.num_frames, np.nan))
                fg = g.create_group("features")
                for k, v in c.features.items():
                    put(fg, k, v)
