"""Checkpoints: written atomically, the last K kept, loadable with
`torch.load(path, weights_only=True)` (tensors and plain data only). Each carries the run's
config as JSON so any tool can rebuild the policy without the training code."""
from __future__ import annotations

import json
import re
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


def save_checkpoint(run_dir: str | Path, step: int, payload: dict, config: dict, keep: int = 3) -> Path:
    path = checkpoint_dir(run_dir) / f"ckpt_{step:012d}.pt"
    data = {"format": FORMAT, "config_json": json.dumps(config, sort_keys=True), **payload}
    with atomic_path(path) as tmp:
        torch.save(data, tmp)
    for old in list_checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path) -> dict:
    """Load and validate one checkpoint file; errors name the file and what is wrong."""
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
    return data


def read_counters(counters: dict) -> dict:
    """A checkpoint's counters as Python numbers: wall time in seconds (float), the rest ints."""
    return {k: (float(v) if k == "wall_seconds" else int(v)) for k, v in counters.items()}


def latest_checkpoint(run_dir: str | Path) -> tuple[Path, dict] | None:
    """The newest checkpoint that loads (older ones are tried if a newer one is damaged)."""
    errors = []
    for p in reversed(list_checkpoints(run_dir)):
        try:
            return p, load_checkpoint(p)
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
