"""The skill-zoo table of the README: what each skill reached on held-out start times, the
env steps and wall time it took, and its learning curve (evaluation points)."""
from __future__ import annotations

import json
from pathlib import Path

from hvc_core.runs.checkpoint import load_checkpoint
from hvc_core.runs.metrics import read_metrics


TRACKED_TARGET = 0.9  # SPEC §4 / the zoo target: fraction of the clip tracked


def steps_to_tracked(evals: list[dict], threshold: float = TRACKED_TARGET) -> int | None:
    """Env steps at the first evaluation whose fraction tracked reached `threshold` (None if none)."""
    return next((int(e["env_steps"]) for e in evals if e["fraction_tracked"] >= threshold), None)


def skill_summary(run_dir: str | Path) -> dict:
    run_dir = Path(run_dir)
    evals = read_metrics(run_dir / "eval.jsonl")
    from hvc_core.runs.checkpoint import list_checkpoints
    ck = list_checkpoints(run_dir)
    counters = load_checkpoint(ck[-1])["counters"] if ck else {}
    cfg = json.loads((run_dir / "config.json").read_text())
    last = evals[-1] if evals else {}
    reached = steps_to_tracked(evals)
    refined = cfg.get("kind") == "refine"  # refine-ll: its source is the skill it refines
    continued_from = (cfg.get("source") if refined else cfg.get("init_from")) or ""
    # A run continued from a policy that already tracked cannot say when that was reached.
    reached_before = bool(continued_from and evals and reached == int(evals[0]["env_steps"]))
    return {"run": run_dir.name, "refined": refined, "controller": cfg.get("controller"), "clip": cfg.get("clip") or "",
            "continued_from": continued_from, "reached_before": reached_before,
            "env_steps": int(counters.get("env_steps", 0)), "search_env_steps": int(counters.get("search_env_steps", 0)), "wall_s": float(counters.get("wall_seconds", 0.0)),
            "fraction_tracked": last.get("fraction_tracked"), "mean_reward": last.get("mean_reward"),
            "steps_to_tracked": None if reached_before else reached,
            "curve": [(int(e["env_steps"]), round(e["fraction_tracked"], 3), round(e["mean_reward"], 3)) for e in evals]}


def markdown_table(runs: list[str | Path], curve_points: int = 6) -> str:
    rows = [skill_summary(r) for r in runs]
    out = ["| skill run | controller | clip | env steps | wall time | fraction tracked | mean reward "
           f"| env steps to tracked ≥ {TRACKED_TARGET} | learning curve: env steps → (tracked, reward) |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c = r["curve"]
        if len(c) > curve_points:
            idx = [round(i * (len(c) - 1) / (curve_points - 1)) for i in range(curve_points)]
            c = [c[i] for i in idx]
        curve = ", ".join(f"{s // 1000}k → ({t:.2f}, {w:.2f})" for s, t, w in c)
        ft = "—" if r["fraction_tracked"] is None else f"{r['fraction_tracked']:.3f}"
        mr = "—" if r["mean_reward"] is None else f"{r['mean_reward']:.3f}"
        reached = ("in its source run" if r["reached_before"] else "not yet" if r["steps_to_tracked"] is None
                   else f"{r['steps_to_tracked']:,}")
        how = "refined from" if r["refined"] else "from"
        name = r["run"] + (f" ({how} {Path(r['continued_from']).name})" if r["continued_from"] else "")
        steps = f"{r['env_steps']:,}" + (f" + {r['search_env_steps']:,} in searches" if r["search_env_steps"] else "")
        out.append(f"| {name} | {r['controller']} | {r['clip']} | {steps} | {r['wall_s'] / 60:.0f} min "
                   f"| {ft} | {mr} | {reached} | {curve} |")
    return "\n".join(out)
