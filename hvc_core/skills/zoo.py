"""The shipped skill zoo: small policy-only checkpoints trained by hvc's own trainer."""
from __future__ import annotations

from pathlib import Path

import torch

from hvc_core.io import atomic_path
from hvc_core.runs.checkpoint import FORMAT, load_checkpoint, resolve_checkpoint

ZOO_DIR = Path(__file__).resolve().parent.parent / "data" / "skills"
# The paper's standard four behaviours and the clips that provide them.
STANDARD_SKILLS = {"stand": "77_02", "run": "09_04", "left_turn": "16_41", "right_turn": "16_49"}


def zoo_entries() -> list[tuple[str, Path]]:
    if not ZOO_DIR.is_dir():
        return []
    return [(p.stem, p) for p in sorted(ZOO_DIR.glob("*.pt"))]


def _source_name(path: Path) -> str:
    """A run's folder name, or for one checkpoint of a run "<run>/checkpoints/<file>"."""
    if path.is_file() and path.parent.name == "checkpoints":
        return f"{path.parent.parent.name}/checkpoints/{path.name}"
    return path.name


def export_skill(run_or_checkpoint: str | Path, name: str, out_dir: Path = ZOO_DIR) -> Path:
    """Write the policy of a run's latest checkpoint to the zoo, with its critic so that
    `train-ll --init-from` can continue the skill without learning a critic afresh (no
    replay, no optimizer state: they are most of a checkpoint's size)."""
    src = resolve_checkpoint(run_or_checkpoint)
    data = load_checkpoint(src)
    small = {"format": FORMAT, "config_json": data["config_json"], "obs_size": data["obs_size"],
             "action_size": data["action_size"], "learner_steps": data["learner_steps"],
             "counters": data["counters"], "learner": {k: data["learner"][k] for k in ("policy", "q") if k in data["learner"]},
             "source_run": _source_name(Path(run_or_checkpoint))}
    path = Path(out_dir) / f"{name}.pt"
    with atomic_path(path) as tmp:
        torch.save(small, tmp)
    return path
