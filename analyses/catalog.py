"""What the dashboard can show: run folders with recorded episodes and sweep folders, from
the runs folder and from what ships in hvc_core/data (so that a fresh clone shows the
shipped agents and sweeps), and cache keys that change when a file does."""
from __future__ import annotations

from pathlib import Path

SHIPPED = Path(__file__).resolve().parents[1] / "hvc_core" / "data"


def recorded_runs(runs_dir: str | Path) -> dict[str, Path]:
    """name → folder holding episodes/*.h5: runs (and runs/demo/<agent>) under the runs
    folder, then the shipped agents' recorded episodes (hvc_core/data/agents/<agent>/)."""
    out: dict[str, Path] = {}
    root = Path(runs_dir)
    cands = []
    if root.is_dir():
        cands += [p for p in sorted(root.iterdir()) if p.is_dir()]
        cands += [q for p in sorted(root.iterdir()) if p.is_dir() for q in sorted(p.iterdir()) if q.is_dir()]
    for p in cands:
        if any((p / "episodes").glob("episode_*.h5")):
            out[str(p.relative_to(root))] = p
    agents = SHIPPED / "agents"
    if agents.is_dir():
        for p in sorted(agents.iterdir()):
            if p.is_dir() and any((p / "episodes").glob("episode_*.h5")):
                out[f"shipped/{p.name}"] = p
    return out


def sweep_folders(runs_dir: str | Path) -> dict[str, Path]:
    """name → sweep folder (an index.json): runs/sweeps/*, then the shipped hvc_core/data/sweeps/*."""
    out = {}
    for base, prefix in ((Path(runs_dir) / "sweeps", ""), (SHIPPED / "sweeps", "shipped/")):
        if base.is_dir():
            for p in sorted(base.iterdir()):
                if (p / "index.json").is_file():
                    out[prefix + p.name] = p
    return out


def stamp(*paths: str | Path) -> tuple:
    """(path, size, mtime) of each file — and of every file under a folder — for cache keys."""
    out = []
    for p in map(Path, paths):
        files = sorted(p.rglob("*")) if p.is_dir() else [p]
        out += [(str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in files if f.is_file()]
    return tuple(out)
