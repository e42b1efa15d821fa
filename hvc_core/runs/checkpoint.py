"""Checkpoints: written atomically, the last K kept, loadable with
`torch.load(path, weights_only=True)` (tensors and plain data only). Each carries the run's
config as JSON so any tool can rebuild the policy without the training code.

A replay buffer (a high-level run's is ~1 GB) is written beside its checkpoint as
`replay_<step>.pt`, and only the newest one is kept: resuming needs the last replay only, and
tools that read a checkpoint for its policy or counters never load it."""
from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import torch

from hvc_core.io import atomic_path

FORMAT = "hvc-checkpoint-v1"
_NAME = re.compile(r"^ckpt_(\d{12})\.pt$")


class CheckpointError(ValueError):
    pass


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    d = checkpoint_dir(run_dir)
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if _NAME.match(p.name))


def remove_partial_writes(run_dir: str | Path) -> None:
    """Delete the temp files of a process killed mid-write (their rename never happened)."""
    for pattern in (".ckpt_*.tmp.pt", ".replay_*.tmp.pt"):
        for stale in checkpoint_dir(run_dir).glob(pattern):
            stale.unlink(missing_ok=True)


def replay_path(checkpoint: str | Path) -> Path:
    """Where the replay saved with `checkpoint` lies."""
    checkpoint = Path(checkpoint)
    return checkpoint.with_name("replay_" + checkpoint.name[len("ckpt_"):])


def save_checkpoint(run_dir: str | Path, step: int, payload: dict, config: dict, keep: int = 3) -> Path:
    """Write `payload` (its "replay", if any, to its own file) and drop all but the last
    `keep` checkpoints; a new replay replaces the older ones only once both files are written."""
    path = checkpoint_dir(run_dir) / f"ckpt_{step:012d}.pt"
    payload = dict(payload)
    replay = payload.pop("replay", None)
    if replay is not None:
        with atomic_path(replay_path(path)) as tmp:
            torch.save({"format": FORMAT, "replay": replay}, tmp)
    data = {"format": FORMAT, "config_json": json.dumps(config, sort_keys=True), **payload}
    with atomic_path(path) as tmp:
        torch.save(data, tmp)
    for old in list_checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
        replay_path(old).unlink(missing_ok=True)
    if replay is not None:
        for old in checkpoint_dir(run_dir).glob("replay_*.pt"):
            if old != replay_path(path):
                old.unlink(missing_ok=True)
    return path


def _load_replay(checkpoint: Path) -> dict | None:
    """The replay saved with `checkpoint`, or None (none kept, or unreadable: a resume then
    refills the replay from fresh episodes rather than losing the checkpoint)."""
    p = replay_path(checkpoint)
    if not p.is_file():
        return None
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
        if isinstance(data, dict) and data.get("format") == FORMAT and isinstance(data.get("replay"), dict):
            return data["replay"]
        problem = "not an hvc replay file"
    except Exception as e:
        problem = f"{type(e).__name__}: {str(e)[:120]}"
    warnings.warn(f"{p}: replay not readable ({problem}); resuming with an empty replay", stacklevel=3)
    return None


def load_checkpoint(path: str | Path, replay: bool = False) -> dict:
    """Load and validate one checkpoint file; errors name the file and what is wrong. With
    `replay`, the replay saved beside it is loaded too (as data["replay"]) when it is kept."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, wrong file type, non-weights pickle …
        raise CheckpointError(f"{path}: not a readable hvc checkpoint ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: expected format {FORMAT!r}, got {data.get('format') if isinstance(data, dict) else type(data).__name__!r}")
    for key in ("config_json", "learner", "counters"):
        if key not in data:
            raise CheckpointError(f"{path}: checkpoint lacks {key!r}")
    data["config"] = json.loads(data["config_json"])
    if not replay:
        data.pop("replay", None)  # checkpoints written before replays had their own file
    elif "replay" not in data:
        r = _load_replay(path)
        if r is not None:
            data["replay"] = r
    return data


def read_counters(counters: dict) -> dict:
    """A checkpoint's counters as Python numbers: wall time in seconds (float), the rest ints."""
    return {k: (float(v) if k == "wall_seconds" else int(v)) for k, v in counters.items()}


def latest_checkpoint(run_dir: str | Path, replay: bool = False) -> tuple[Path, dict] | None:
    """The newest checkpoint that loads (older ones are tried if a newer one is damaged)."""
    errors = []
    for p in reversed(list_checkpoints(run_dir)):
        try:
            return p, load_checkpoint(p, replay=replay)
        except CheckpointError as e:
            errors.append(str(e))
    if errors:
        raise CheckpointError("; ".join(errors))
    return None


def resolve_checkpoint(target: str | Path) -> Path:
    """A checkpoint file, or the newest checkpoint of a run folder."""
    target = Path(target)
    if target.is_dir():
        ckpts = list_checkpoints(target)
        if not ckpts:
            raise CheckpointError(f"{target}: run folder has no checkpoints")
        return ckpts[-1]
    return target
