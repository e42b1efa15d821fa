"""Metrics of a run, written for TensorBoard and as JSON lines for the dashboard.

A trainer killed between two checkpoints has written rows past the checkpoint it will resume
from; the resumed process writes them again. So a checkpoint stores where each writer's file
stood (`positions`), and a writer opened at a checkpoint (`resume_point`) first cuts its file
back to there, and has TensorBoard purge its events past the checkpoint's learner step: the
curves of a resumed run are one line, for any trainer that uses these writers.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from hvc_core.io import atomic_path

POSITIONS_KEY = "metrics_positions"  # where a checkpoint keeps `positions(...)`


@dataclasses.dataclass(frozen=True)
class ResumePoint:
    """Where a writer's file continues: after its first `rows` rows, or, where the checkpoint
    predates stored positions (`rows` None), after the rows at or before `learner_steps`."""
    learner_steps: int
    rows: int | None = None


FROM_START = ResumePoint(learner_steps=-1, rows=0)


def resume_point(checkpoint: dict | None, name: str) -> ResumePoint:
    """The resume point of writer `name` for a trainer starting from `checkpoint` (a loaded
    checkpoint, or None for a start from scratch, which discards what an earlier attempt wrote)."""
    if checkpoint is None:
        return FROM_START
    rows = checkpoint.get(POSITIONS_KEY, {}).get(name, {}).get("rows")
    return ResumePoint(int(checkpoint.get("learner_steps", 0)), None if rows is None else int(rows))


def positions(*writers: "MetricsWriter") -> dict:
    """What a checkpoint stores so that resuming from it cuts each writer's file back to now."""
    return {w.name: {"rows": w.rows} for w in writers}


def _parse(line: str) -> dict | None:
    try:
        row = json.loads(line)
    except json.JSONDecodeError:
        return None
    return row if isinstance(row, dict) else None


def cut_back(path: Path, at: ResumePoint) -> int:
    """Keep the complete rows of `path` up to `at` (a torn last line goes too); the file is
    replaced atomically, so an interrupted cut leaves it as it was. Returns the rows kept."""
    if not path.exists():
        return 0
    original = path.read_text()
    rows = [r for r in (_parse(line) for line in original.splitlines()) if r is not None]
    if at.rows is not None:
        kept = rows[:at.rows]
    else:
        kept = [r for r in rows if int(r.get("learner_steps", 0)) <= at.learner_steps]
    text = "".join(json.dumps(r) + "\n" for r in kept)
    if text != original:
        with atomic_path(path) as tmp:
            tmp.write_text(text)
    return len(kept)


class MetricsWriter:
    """Appends one JSON object per line (flushed, so readers see whole lines) and mirrors
    scalars to TensorBoard. The x-axis is always `learner_steps` (transitions processed).
    `resume_at` cuts what the file holds back to that point first (see the module's text);
    without it the writer appends to whatever is there."""

    def __init__(self, run_dir: str | Path, name: str = "metrics", tensorboard: bool = True,
                 resume_at: ResumePoint | None = None):
        self.path = Path(run_dir) / f"{name}.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.name = name
        if resume_at is not None:
            self.rows = cut_back(self.path, resume_at)
        else:
            self.rows = len(read_metrics(self.path))
        self._f = open(self.path, "a", buffering=1)
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter
            # TensorBoard hides the events at steps ≥ purge_step written before this one
            purge = resume_at.learner_steps + 1 if resume_at is not None else None
            self._tb = SummaryWriter(str(Path(run_dir) / "tb"), purge_step=purge)

    def write(self, row: dict) -> None:
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}
        self._f.write(json.dumps(clean) + "\n")
        self.rows += 1
        if self._tb is not None:
            step = int(row.get("learner_steps", 0))
            for k, v in row.items():
                if k != "learner_steps" and isinstance(v, (int, float)) and math.isfinite(v):
                    self._tb.add_scalar(f"{self.name}/{k}", v, step)

    def close(self) -> None:
        self._f.close()
        if self._tb is not None:
            self._tb.close()


def read_metrics(path: str | Path) -> list[dict]:
    """All complete lines of a metrics file; a partial last line (being written) is skipped."""
    p = Path(path)
    if not p.exists():
        return []
    return [r for r in (_parse(line) for line in p.read_text().splitlines()) if r is not None]
