"""BVH files → reference clips in a library: parse, drop the conversion T-pose, retarget,
differentiate, isolate and blend a gait cycle, pose the humanoid for features."""
from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np

from hvc_core.mocap.bvh import Bvh, parse_bvh
from hvc_core.mocap.clip import Clip, CycleConfig, ReferencePoser, blend_cycle, finite_difference_qvel, find_cycle
from hvc_core.mocap.retarget import RetargetConfig, RetargetResult, Retargeter


def drop_tpose(bvh: Bvh) -> tuple[Bvh, bool]:
    """Remove a leading conversion T-pose: a first frame whose joint rotations are nearly all
    exactly zero while the next frame's are not."""
    if bvh.num_frames < 2:
        return bvh, False
    rot_cols = [j.channel_start + k for j in bvh.joints[1:] for k, c in enumerate(j.channels)
                if c.endswith("rotation")]
    zeros = (bvh.motion[:2, rot_cols] == 0).mean(axis=1)
    if zeros[0] >= 0.7 and zeros[1] < 0.5:
        return dataclasses.replace(bvh, motion=bvh.motion[1:]), True
    return bvh, False


def read_manifest(folder: Path) -> dict[str, str]:
    """Clip id -> category from a MANIFEST.csv beside the BVH files, if there is one."""
    path = folder / "MANIFEST.csv"
    if not path.is_file():
        return {}
    with open(path, newline="") as f:
        return {row["id"]: row.get("category", "") for row in csv.DictReader(f) if "id" in row}


def collect_bvh_paths(inputs: list[str | Path]) -> list[Path]:
    paths: list[Path] = []
    for item in inputs:
        p = Path(item)
        paths.extend(sorted(p.glob("*.bvh")) if p.is_dir() else [p])
    return paths


class ClipImporter:
    """Builds `Clip`s from BVH files; holds the retargeter and poser (build once)."""

    def __init__(self, mapping: dict[str, str] | None = None, retarget: RetargetConfig = RetargetConfig(),
                 cycle: CycleConfig = CycleConfig()):
        self.retargeter = Retargeter(mapping, retarget)
        self.poser = ReferencePoser(self.retargeter.model)
        self.cycle = cycle
        self._mirror = None  # built on the first mirrored import

    def import_file(self, path: str | Path, category: str = "") -> Clip:
        return self._import(path, category)[0]

    def import_mirrored(self, path: str | Path, category: str = "") -> tuple[Clip, Clip]:
        """The clip and its left–right mirror `<id>_mirror` (hvc_core.mocap.mirror), whose fit
        error is measured like the original's: the mirrored poses against the reflected BVH
        joints (left and right swapped), over the same frames."""
        from hvc_core.mocap.mirror import ClipMirror, counterpart
        clip, res = self._import(path, category)
        if self._mirror is None:
            self._mirror = ClipMirror(self.retargeter.model)
        unpaired = sorted(b for b in res.bodies if counterpart(b, self.retargeter.humanoid.body_ids) not in res.bodies)
        if unpaired:
            raise ValueError(f"{path}: the mapping has no counterpart for {unpaired}; cannot measure the mirror's fit")
        m = self._mirror
        targets = m.maps.world_points(res.targets, res.bodies)
        err = np.linalg.norm(self.retargeter.body_positions(m.mirror_qpos(res.qpos), res.bodies) - targets, axis=-1)
        err = err[clip.source_frames[0]:clip.source_frames[1]]
        mirrored = m.mirror_clip(clip, (err.mean(axis=1), float(err.mean()), float(err.max())))
        _check_finite(mirrored, path)
        return clip, mirrored

    def _import(self, path: str | Path, category: str = "") -> tuple[Clip, RetargetResult]:
        path = Path(path)
        bvh, _ = drop_tpose(parse_bvh(path))
        res = self.retargeter.retarget(bvh)
        rate = self.retargeter.config.frame_rate
        model, h = self.retargeter.model, self.retargeter.humanoid
        qpos = res.qpos
        qvel = finite_difference_qvel(model, qpos, 1.0 / rate)
        per_frame = res.body_error.mean(axis=1)
        cyc = find_cycle(qpos, qvel, h, rate, self.cycle) if len(qpos) > 2 else None
        clip = Clip(id=path.stem, source=path.name, category=category, frame_rate=rate,
                    qpos=qpos, qvel=qvel, source_frames=(0, len(qpos)))
        if cyc is not None:
            start, end, _ = cyc
            loop, disp = blend_cycle(qpos, start, end)
            clip.qpos, clip.cyclic, clip.cycle_displacement = loop, True, disp
            clip.qvel = finite_difference_qvel(model, loop, 1.0 / rate, disp)
            clip.source_frames = (start, end)
            per_frame = per_frame[start:end]
            body_err = res.body_error[start:end]
        else:
            body_err = res.body_error
        clip.fit_error_per_frame = per_frame
        clip.fit_error_mean, clip.fit_error_max = float(body_err.mean()), float(body_err.max())
        clip.features = self.poser.features(clip.qpos, clip.qvel)
        _check_finite(clip, path)
        return clip, res


def _check_finite(clip: Clip, path: Path) -> None:
    """Refuse a clip with NaN or inf anywhere: the parser bounds every value, so this means
    motion the retargeting could not follow, and it must not reach a library."""
    arrays = {"qpos": clip.qpos, "qvel": clip.qvel, **{f"features.{k}": v for k, v in clip.features.items()}}
    bad = [k for k, v in arrays.items() if not np.all(np.isfinite(v))]
    if bad or not np.isfinite(clip.fit_error_mean):
        raise ValueError(f"{path}: retargeting gave non-finite values in {bad or ['fit error']} "
                         "(motion too fast or too far for the humanoid?)")
