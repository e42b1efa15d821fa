"""Approaches × tasks (Fig. 6) and ablations (Fig. A.4) from sweep folders: learning curves as
mean ± standard error over seeds (against learner steps or env steps), and final performance
as the interquartile mean with stratified bootstrap 95 % CIs (rliable)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from hvc_core.runs.metrics import read_metrics


def sweep_groups(sweep: str | Path) -> dict[str, list[Path]]:
    """label → run folders of a sweep (its index.json)."""
    sweep = Path(sweep)
    index = json.loads((sweep / "index.json").read_text())
    groups: dict[str, list[Path]] = {}
    for r in index["runs"]:
        groups.setdefault(r["label"], []).append(sweep / r["folder"])
    return groups


def curves(groups: dict[str, list[Path]], metric: str = "episode_return", x: str = "learner_steps",
           points: int = 25) -> pd.DataFrame:
    """Long table (group, x, mean, se, n): each seed's curve interpolated onto a common grid
    up to the shortest seed's end, then mean and standard error over seeds."""
    rows = []
    for label, runs in groups.items():
        series = []
        for r in runs:
            m = [row for row in read_metrics(Path(r) / "metrics.jsonl") if metric in row and x in row
                 and row[metric] is not None]
            if len(m) >= 2:
                series.append((np.array([row[x] for row in m], float), np.array([row[metric] for row in m], float)))
        if not series:
            continue
        grid = np.linspace(max(s[0][0] for s in series), min(s[0][-1] for s in series), points)
        ys = np.array([np.interp(grid, sx, sy) for sx, sy in series])
        se = ys.std(0, ddof=1) / np.sqrt(len(ys)) if len(ys) > 1 else np.zeros(len(grid))
        for g, m, s in zip(grid, ys.mean(0), se):
            rows.append({"group": label, x: g, "mean": m, "se": s, "n": len(ys)})
    return pd.DataFrame(rows)


def final_scores(groups: dict[str, list[Path]], metric: str = "episode_return", last: int = 3) -> dict[str, np.ndarray]:
    """Per group, each seed's final performance: the mean of its last `last` logged values."""
    out = {}
    for label, runs in groups.items():
        vals = []
        for r in runs:
            m = [row[metric] for row in read_metrics(Path(r) / "metrics.jsonl") if row.get(metric) is not None]
            if m:
                vals.append(float(np.mean(m[-last:])))
        if vals:
            out[label] = np.array(vals)
    return out


def run_rows(sweep: str | Path, metric: str = "episode_return", last: int = 3) -> list[dict]:
    """One row per run of a sweep that has a metric log: its label, seed and status (from the
    index), env and learner steps and wall time reached (the index's result, else the log's last
    row; None for logs written before rows carried it), the final performance as
    `final_scores` reads it, and the last logged window's episode length and task measure."""
    sweep = Path(sweep)
    index = json.loads((sweep / "index.json").read_text())
    rows = []
    for r in index["runs"]:
        m = [row for row in read_metrics(sweep / r["folder"] / "metrics.jsonl") if row.get(metric) is not None]
        if not m:
            continue
        result = r.get("result") or {}
        rows.append({"run": r["name"], "group": r["label"], "seed": r.get("seed"), "status": r.get("status"),
                     "env_steps": int(m[-1]["env_steps"]), "learner_steps": int(m[-1]["learner_steps"]),
                     "wall_seconds": result.get("wall_seconds", m[-1].get("wall_seconds")),
                     "final": float(np.mean([row[metric] for row in m[-last:]])),
                     "last_episode_length": m[-1].get("episode_length"), "last_task_measure": m[-1].get("task_measure")})
    return rows


RUN_TABLE_COLUMNS = ["group", "seed", "status", "env_steps", "learner_steps", "wall_minutes", "final",
                     "last_episode_length", "last_task_measure", "shared_from"]


def run_table(sweep: str | Path, metric: str = "episode_return", last: int = 3) -> pd.DataFrame:
    """Every run the sweep's index lists, one row each in grid order, so that what is still to
    run shows beside what ran: `run_rows`' numbers (wall time in minutes) where the run has a
    metric log, blanks where it has none (pending), and the sweep a shared run came from."""
    sweep = Path(sweep)
    index = json.loads((sweep / "index.json").read_text())
    have = {r["run"]: r for r in run_rows(sweep, metric, last)}
    rows = []
    for r in index["runs"]:
        got = have.get(r["name"], {})
        wall = got.get("wall_seconds")
        rows.append({"group": r["label"], "seed": r.get("seed"), "status": r.get("status", "finished" if got else "pending"),
                     "env_steps": got.get("env_steps"), "learner_steps": got.get("learner_steps"),
                     "wall_minutes": None if wall is None else round(wall / 60.0, 1), "final": got.get("final"),
                     "last_episode_length": got.get("last_episode_length"),
                     "last_task_measure": got.get("last_task_measure"), "shared_from": r.get("shared_from", "")})
    return pd.DataFrame(rows, columns=RUN_TABLE_COLUMNS)


def _bootstrap(scores: np.ndarray, seed: int):
    """rliable's stratified bootstrap over runs, built on arch ≥ 8 (which names its random
    generator `seed`; rliable 1.2 still passes it as `random_state`)."""
    from arch.bootstrap import IIDBootstrap
    from rliable.library import StratifiedBootstrap
    bs = StratifiedBootstrap.__new__(StratifiedBootstrap)
    IIDBootstrap.__init__(bs, scores, seed=seed)
    bs._args_shape = scores.shape
    bs._num_tasks = scores.shape[1]
    bs._parameters = [bs._num_tasks, False]
    bs._task_bootstrap = False
    bs._strata_indices = bs._get_strata_indices()
    return bs


def iqm_table(scores: dict[str, np.ndarray], reps: int = 2000, seed: int = 0) -> pd.DataFrame:
    """IQM of each group's final scores with a 95 % stratified bootstrap CI (rliable)."""
    from rliable import metrics
    rows = []
    for label, v in scores.items():
        x = np.asarray(v, float).reshape(-1, 1)  # (runs, tasks = 1)
        iqm = float(metrics.aggregate_iqm(x))
        if len(x) > 1:
            np.random.seed(seed)  # rliable's resampling draws from NumPy's global generator
            lo, hi = _bootstrap(x, seed).conf_int(lambda a: np.array([metrics.aggregate_iqm(a)]), reps=reps,
                                                  size=0.95, method="percentile")[:, 0]
        else:
            lo = hi = iqm
        rows.append({"group": label, "runs": len(x), "iqm": iqm, "ci95_low": float(lo), "ci95_high": float(hi)})
    return pd.DataFrame(rows)
