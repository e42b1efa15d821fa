"""The high-level half of `hvc demo`: every shipped agent (hvc_core/data/agents) evaluated
on recorded episodes into `<out>/<agent>/` (its config and shipped metrics beside them, so
the folder reads as a run), then one report over them and the shipped sweeps
(hvc_core/data/sweeps: the ablation and approaches curves), `<out>/report.html`, and the
PDF when Debian's Chromium is there."""
from __future__ import annotations

import shutil
from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")


def demo_high_level(out: str | Path, episodes: int = 3) -> dict | None:
    from analyses.report import build_report
    from hvc_core.highlevel.evaluate import AGENTS_DIR, evaluate
    from hvc_core.io import write_json_atomic
    from hvc_core.runs.checkpoint import load_checkpoint
    out = Path(out)
    agents = sorted(AGENTS_DIR.glob("*.pt"))
    if not agents:
        print(f"\n(no shipped high-level agents in {AGENTS_DIR})")
        return None
    folders = []
    for path in agents:
        run = out / path.stem
        run.mkdir(parents=True, exist_ok=True)
        write_json_atomic(run / "config.json", load_checkpoint(path)["config"])
        metrics = path.with_suffix(".metrics.jsonl")
        if metrics.is_file():
            shutil.copyfile(metrics, run / "metrics.jsonl")
        old = run / "episodes"
        if old.is_dir():
            shutil.rmtree(old)
        print(f"\n== {path.stem}: {episodes} recorded episodes (hvc eval-hl --record) ==")
        res = evaluate(path, episodes=episodes, record=True, out_dir=run)
        print({k: v for k, v in res.items() if k not in ("checkpoint", "records")})
        folders.append(run)
    shipped_sweeps = AGENTS_DIR.parent / "sweeps"
    sweeps = sorted(p for p in shipped_sweeps.iterdir() if (p / "index.json").is_file()) if shipped_sweeps.is_dir() else []
    print(f"\n== report (hvc report): {len(folders)} agents, {len(sweeps)} shipped sweeps ==")
    pdf = out / "report.pdf" if CHROMIUM.exists() else None
    return build_report(folders + sweeps, out / "report.html", pdf=pdf, title="hvc demo")
