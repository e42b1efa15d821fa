"""Metrics of a run, written for TensorBoard and as JSON lines for the dashboard."""
from __future__ import annotations

import json
import math
from pathlib import Path


class MetricsWriter:
    """Appends one JSON object per line (flushed, so readers see whole lines) and mirrors
    scalars to TensorBoard. The x-axis is always `learner_steps` (transitions processed)."""

    def __init__(self, run_dir: str | Path, name: str = "metrics", tensorboard: bool = True):
        self.path = Path(run_dir) / f"{name}.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a", buffering=1)
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter
            self._tb = SummaryWriter(str(Path(run_dir) / "tb"))
        self.name = name

    def write(self, row: dict) -> None:
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}
        self._f.write(json.dumps(clean) + "\n")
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
    rows = []
    p = Path(path)
    if not p.exists():
        return rows
    for line in p.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows
