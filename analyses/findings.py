"""The paper's findings, checked on hvc's own runs and reported whether or not they hold:

1. fragments ≥ switching ≥ steerable on go-to-target (Fig. 6): final-return IQMs with 95 %
   bootstrap CIs from an approaches sweep (grid over `controller`);
2. shorter fragments better at the end, longer ones rising earlier (Fig. A.4): from a
   fragment-length sweep, the final IQM per length and the mean return over the first
   quarter of learner steps;
3. many fragments never selected by the query agent (Fig. A.3): k/N from query records;
4. transitions structured within clips (Fig. A.5): the share of consecutive decisions that
   stay in one clip, against the share a uniform choice would give.

Each finding is "holds", "does not hold" or "not measured" (with what is missing)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def _sweep_kind(folder: Path) -> str:
    idx = json.loads((folder / "index.json").read_text())
    grid = (idx.get("spec") or {}).get("grid") or {}
    if "controller" in grid:
        return "approaches"
    frags = grid.get("fragments", [])
    if frags and all("len" in str(f) and "dup" not in str(f) for f in frags):
        return "fragment_length"
    return "other"


def approaches(folder: Path) -> dict:
    from analyses.comparison import final_scores, iqm_table, sweep_groups
    scores = final_scores(sweep_groups(folder))
    t = iqm_table(scores).set_index("group")
    need = [c for c in ("fragments", "switching", "steerable") if c in t.index]
    if len(need) < 3:
        return {"status": "not measured", "why": f"the sweep has {need}, not all of fragments, switching, steerable"}
    f, s, st = (t.loc[c] for c in ("fragments", "switching", "steerable"))
    holds = f["iqm"] >= s["iqm"] >= st["iqm"]
    sure = f["ci95_low"] > s["ci95_high"] and s["ci95_low"] > st["ci95_high"]
    return {"status": "holds" if holds else "does not hold", "separated_by_cis": bool(sure),
            "seeds": {c: len(scores[c]) for c in need},
            "iqm": {c: [float(t.loc[c, "iqm"]), float(t.loc[c, "ci95_low"]), float(t.loc[c, "ci95_high"])]
                    for c in need}}


def fragment_length(folder: Path) -> dict:
    from analyses.comparison import curves, final_scores, iqm_table, sweep_groups
    g = sweep_groups(folder)
    scores = final_scores(g)  # runs with a metric log only (pending runs have none)
    t = iqm_table(scores).set_index("group")
    c = curves(g, "episode_return", "learner_steps")
    if c.empty or len(t) < 2:
        return {"status": "not measured", "why": "the sweep's runs have no curves yet"}
    early = {grp: float(sub.sort_values("learner_steps")["mean"].iloc[: max(1, len(sub) // 4)].mean())
             for grp, sub in c.groupby("group")}
    length = lambda k: int("".join(ch for ch in k if ch.isdigit()) or 0)  # noqa: E731
    ks = sorted(t.index, key=length)
    end_holds = t.loc[ks[0], "iqm"] >= t.loc[ks[-1], "iqm"]
    early_holds = early[ks[-1]] >= early[ks[0]]
    return {"status": "holds" if end_holds and early_holds else "does not hold",
            "seeds": {k: len(scores[k]) for k in ks},  # one seed: no spread behind the IQMs
            "final_iqm": {k: float(t.loc[k, "iqm"]) for k in ks}, "early_mean": {k: early[k] for k in ks},
            "shorter_better_at_end": bool(end_holds), "longer_rises_earlier": bool(early_holds)}


def query_unused(records: list[dict], library: dict) -> dict:
    from analyses.query_keys import fragments_selected
    k, n = map(int, fragments_selected(records, library).split("/"))
    return {"status": "holds" if k < n / 2 else "does not hold", "fragments_selected": f"{k}/{n}"}


def within_clip(records: list[dict], library: dict) -> dict:
    from analyses.transitions import transition_density
    d = transition_density(records, library)
    counts = d["counts"]
    n = max(int(counts.sum()), 1)
    same = sum(int(counts[b["start"]:b["stop"], b["start"]:b["stop"]].sum()) for b in d["clips"])
    sizes = np.array([b["stop"] - b["start"] for b in d["clips"]], float)
    chance = float(((sizes / sizes.sum()) ** 2).sum())  # two uniform draws land in one clip
    share = same / n
    return {"status": "holds" if share > chance and d["transitions"] >= 20 else
            ("not measured" if d["transitions"] < 20 else "does not hold"),
            "within_clip_share": share, "uniform_share": chance, "transitions": d["transitions"]}


def findings(runs: list[Path], sweeps: list[Path]) -> list[dict]:
    """One row per finding, from whatever the given folders hold."""
    from analyses.records_io import library_of, load_records
    from hvc_core.runs.records import list_records
    rows = []
    kinds = {s: _sweep_kind(s) for s in sweeps}
    appr = [s for s, k in kinds.items() if k == "approaches"]
    rows.append({"finding": "fragments ≥ switching ≥ steerable on go-to-target (Fig. 6)",
                 **(approaches(appr[0]) if appr else {"status": "not measured", "why": "no approaches sweep given"})})
    fl = [s for s, k in kinds.items() if k == "fragment_length"]
    rows.append({"finding": "shorter fragments better at the end, longer rising earlier (Fig. A.4)",
                 **(fragment_length(fl[0]) if fl else {"status": "not measured", "why": "no fragment-length sweep given"})})
    recs = {r: load_records([r]) for r in runs if list_records(r)}
    q = [(r, v) for r, v in recs.items() if v[0]["attrs"]["controller"] == "query"]
    rows.append({"finding": "many fragments never selected by the query agent (Fig. A.3)",
                 **(query_unused(q[0][1], library_of(q[0][1][0])) if q else
                    {"status": "not measured", "why": "no recorded episodes of a query agent given"})})
    fr = [(r, v) for r, v in recs.items() if v[0]["attrs"]["controller"] == "fragments"]
    if fr:
        r, v = fr[0]
        res = within_clip(v, library_of(v[0]))
        res["run"] = r.name
    else:
        res = {"status": "not measured", "why": "no recorded episodes of a fragments agent given"}
    rows.append({"finding": "transitions structured within clips (Fig. A.5)", **res})
    return rows
