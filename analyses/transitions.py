"""Which fragments the high-level agent sequences (appendix Fig. A.5 and A.6).

A record's decisions name fragments by their position in the library (the controller's
action). The transition matrix counts consecutive decisions a_k → a_{k+1} within each
episode, its rows and columns ordered by source clip (in the library's order) and then by
time in the clip (fragment `index`); density = counts / row sums."""
from __future__ import annotations

import numpy as np

FRAGMENT_CONTROLLERS = ("fragments", "query")


def decided_fragments(record: dict) -> np.ndarray:
    """The fragment (library position) chosen at each decision of a record."""
    c = record["attrs"].get("controller")
    if c not in FRAGMENT_CONTROLLERS:
        raise ValueError(f"{record.get('path', 'record')}: controller {c!r} does not choose fragments "
                         f"(transitions are for {' or '.join(FRAGMENT_CONTROLLERS)})")
    s = record["steps"]
    return np.asarray(s["action"])[np.asarray(s["decision"], bool)].astype(int)


def fragment_order(library: dict) -> tuple[np.ndarray, list[dict]]:
    """Library positions sorted by clip (first appearance) then index; and each clip's
    block [start, stop) in that order."""
    frags = library["fragments"]
    clips = list(dict.fromkeys(f["clip"] for f in frags))
    rank = {c: i for i, c in enumerate(clips)}
    order = np.array(sorted(range(len(frags)), key=lambda p: (rank[frags[p]["clip"]], frags[p]["index"], p)), int)
    blocks, start = [], 0
    for c in clips:
        n = sum(f["clip"] == c for f in frags)
        blocks.append({"clip": c, "start": start, "stop": start + n})
        start += n
    return order, blocks


def transition_density(records: list[dict], library: dict) -> dict:
    """Fragment-to-fragment counts and row-normalised density over all episodes, in clip/time order."""
    order, blocks = fragment_order(library)
    n = len(order)
    where = np.empty(n, int)
    where[order] = np.arange(n)  # library position → row
    counts = np.zeros((n, n), np.int64)
    for r in records:
        a = decided_fragments(r)
        if a.size and (a.min() < 0 or a.max() >= n):
            raise ValueError(f"{r.get('path', 'record')}: fragment {a.max()} outside the library's {n}")
        np.add.at(counts, (where[a[:-1]], where[a[1:]]), 1)
    rows = counts.sum(1, keepdims=True)
    density = np.divide(counts, rows, out=np.zeros((n, n)), where=rows > 0)
    frags = library["fragments"]
    return {"order": [int(frags[p]["id"]) for p in order], "positions": order, "counts": counts,
            "density": density, "clips": blocks, "boundaries": [b["start"] for b in blocks[1:]],
            "transitions": int(counts.sum())}


def _clip_sizes(library: dict) -> dict[str, int]:
    """Distinct fragment times (index values) per clip, for the phase."""
    sizes: dict[str, set] = {}
    for f in library["fragments"]:
        sizes.setdefault(f["clip"], set()).add(f["index"])
    return {c: len(s) for c, s in sizes.items()}


def fragment_timeseries(record: dict, library: dict) -> dict:
    """Per decision: step, fragment id, clip, phase = index / fragments of its clip; and the
    control steps with a reward event (reward > 0)."""
    frags, sizes = library["fragments"], _clip_sizes(library)
    a = decided_fragments(record)
    chosen = [frags[p] for p in a]
    return {"step": np.asarray(record["decisions"]["step"], int),
            "fragment": np.array([f["id"] for f in chosen], int),
            "clip": [f["clip"] for f in chosen],
            "phase": np.array([f["index"] / sizes[f["clip"]] for f in chosen], float),
            "reward_steps": np.flatnonzero(np.asarray(record["steps"]["reward"]) > 0)}


def usage_table(records: list[dict], library: dict) -> list[dict]:
    """Per clip: its fragments, how many were ever used, and its share of all decisions."""
    frags = library["fragments"]
    used = np.concatenate([decided_fragments(r) for r in records]) if records else np.zeros(0, int)
    total = max(len(used), 1)
    rows = []
    for b in fragment_order(library)[1]:
        pos = {p for p, f in enumerate(frags) if f["clip"] == b["clip"]}
        hits = [p for p in used if p in pos]
        rows.append({"clip": b["clip"], "fragments": len(pos), "used": len(set(hits)),
                     "share": len(hits) / total})
    return rows
