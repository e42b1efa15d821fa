"""Tasks for the dashboard and reports: the task table, the random floors shipped in
hvc_core/data/floors.json (written by `hvc tasks floors`), and a random agent's video."""
from __future__ import annotations

import tempfile
from pathlib import Path

import pandas as pd

FLOORS = Path(__file__).resolve().parents[1] / "hvc_core" / "data" / "floors.json"


def task_table() -> pd.DataFrame:
    from hvc_core.cli_tasks import task_rows
    rows = task_rows()
    return pd.DataFrame([{**r, "controllers": ", ".join(r["controllers"]), "bodies": ", ".join(r["bodies"])}
                         for r in rows])


def floors_table(path: str | Path = FLOORS) -> pd.DataFrame:
    """One row per task × controller: mean return, its 95 % CI, length, decisions, measure."""
    from hvc_core.io import read_json
    p = Path(path)
    if not p.is_file():
        return pd.DataFrame()
    data = read_json(p, "floors table")
    rows = []
    for r in data["rows"]:
        measure = next(k for k in ("target_reached_fraction", "mean_distance_m", "balls_collected") if k in r)
        rows.append({"task": r["task"], "controller": r["controller"], "mean_return": r["mean_return"],
                     "ci95_low": r["return_ci95"][0], "ci95_high": r["return_ci95"][1],
                     "mean_length": r["mean_length"], "decisions_per_episode": r["decisions_per_episode"],
                     "measure": measure, "measure_value": r[measure], "episodes": r["episodes"]})
    return pd.DataFrame(rows)


def random_agent_video(task: str, controller: str, seed: int = 0, episodes: int = 2) -> tuple[bytes, dict]:
    """MP4 bytes of a random high level playing (third-person | egocentric), and its summary."""
    from hvc_core.highlevel.play import play
    with tempfile.TemporaryDirectory() as d:
        out = play(task, controller, episodes=episodes, seed=seed, video=Path(d) / "play.mp4", progress=False)
        return (Path(d) / "play.mp4").read_bytes(), out
