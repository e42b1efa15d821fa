"""Run folders: discovery, configs and metrics as tables."""
from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from hvc_core.runs.metrics import read_metrics


class PathOutsideRuns(ValueError):
    pass


def safe_run_path(runs_dir: str | Path, name: str) -> Path:
    """The run folder `name` inside `runs_dir`; anything resolving outside it is refused."""
    root = Path(runs_dir).resolve()
    p = (root / name).resolve()
    if p != root and root not in p.parents:
        raise PathOutsideRuns(f"{name!r} is outside the runs folder {root}")
    return p


def list_runs(runs_dir: str | Path) -> list[dict]:
    """Every folder under runs_dir with a config.json or metrics, newest first."""
    root = Path(runs_dir)
    rows = []
    if not root.is_dir():
        return rows
    for p in sorted(root.iterdir()):
        if not p.is_dir():
            continue
        cfg_path = p / "config.json"
        if not cfg_path.exists() and not (p / "metrics.jsonl").exists():
            continue
        try:
            cfg = json.loads(cfg_path.read_text()) if cfg_path.exists() else {}
        except json.JSONDecodeError:
            cfg = {}  # being written: show what is there
        rows.append({"name": p.name, "path": str(p), "kind": cfg.get("kind", ""), "controller": cfg.get("controller", ""),
                     "clip": cfg.get("clip", ""), "config": cfg,
                     "modified": (p / "metrics.jsonl").stat().st_mtime if (p / "metrics.jsonl").exists() else 0})
    return sorted(rows, key=lambda r: -r["modified"])


def run_metrics(run_dir: str | Path, name: str = "metrics") -> pd.DataFrame:
    """Metrics rows of a run (complete lines only) as a table indexed by learner_steps."""
    rows = read_metrics(Path(run_dir) / f"{name}.jsonl")
    return pd.DataFrame(rows)


def metric_names(df: pd.DataFrame) -> list[str]:
    return sorted(c for c in df.columns if c != "learner_steps" and pd.api.types.is_numeric_dtype(df[c])
                  and df[c].notna().any())


def overlay(runs_dir: str | Path, names: list[str], metric: str) -> pd.DataFrame:
    """Long table (run, learner_steps, value) of one metric over several runs."""
    parts = []
    for n in names:
        df = run_metrics(safe_run_path(runs_dir, n))
        if metric in df.columns:
            sub = df[["learner_steps", metric]].dropna()
            parts.append(pd.DataFrame({"run": n, "learner_steps": sub["learner_steps"], "value": sub[metric]}))
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=["run", "learner_steps", "value"])
