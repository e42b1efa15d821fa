"""The analyses' figures in a report's recorded-episodes section: saliency (shared scale),
decisions over time, fragment transition density, query-key PCA and the 3-D view — each
drawn from the same analysis functions the CLI (`hvc analyse`) and the dashboard call."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from analyses.report import SECTION_HOOKS, _img, _png


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _records(paths):
    from analyses.records_io import load_records
    return load_records(paths)


def saliency_html(run: Path, paths: list[Path]) -> str:
    from analyses import saliency as S
    from analyses.records_io import agent_of, one_checkpoint
    recs = [r for r in _records(paths) if "frame" in r["steps"]]
    if not recs:
        return ""
    import torch
    torch.set_num_threads(1)
    one_checkpoint(recs)
    res = S.saliency_set(agent_of(recs[0]), recs[:2])
    r, rec = res[0], recs[0]
    if not len(r["steps"]):
        return ""
    frames = rec["steps"]["frame"]
    plt = _plt()
    k = min(6, len(r["steps"]))
    fig, axes = plt.subplots(2, k, figsize=(1.6 * k, 3.4), squeeze=False)
    for i in range(k):
        t = r["steps"][i]
        axes[0, i].imshow(frames[t])
        axes[1, i].imshow(S.overlay(frames[t], r["maps"][i]))
        axes[0, i].set_title(f"step {t}", fontsize=7)
        for a in axes[:, i]:
            a.axis("off")
    cap = (f"gradient saliency of log π(a|h) at the first decisions of episode {rec['attrs']['seed']} (bottom), "
           f"one clip g = {r['clip']:.3g} and normaliser for the set")
    return _img(_png(fig), cap)


def decisions_html(run: Path, paths: list[Path]) -> str:
    from analyses.decisions import decisions_over_time
    rec = _records(paths[:1])[0]
    d = decisions_over_time(rec)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 2.6))
    ax.plot(d["step"], d["value"], label="value")
    ax.plot(d["step"], d["entropy"], label="entropy")
    rw = np.flatnonzero(np.asarray(d["reward"]) > 0)
    ax.scatter(rw, np.zeros_like(rw), marker="|", color="k", label="reward")
    ax.set_xlabel("control step")
    ax.legend(fontsize=7)
    return _img(_png(fig), f"decisions over time, episode {rec['attrs']['seed']}: value and entropy at each decision")


def transitions_html(run: Path, paths: list[Path]) -> str:
    from analyses import transitions as T
    from analyses.records_io import library_of
    recs = _records(paths)
    if recs[0]["attrs"].get("controller") not in ("fragments", "query"):
        return ""
    lib = library_of(recs[0])
    d = T.transition_density(recs, lib)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 4.2))
    ax.imshow(d["density"], cmap="magma", interpolation="nearest")
    for b in d["boundaries"]:
        ax.axhline(b - 0.5, color="w", lw=0.5)
        ax.axvline(b - 0.5, color="w", lw=0.5)
    ax.set_xlabel("to fragment (by clip, then time in clip)")
    ax.set_ylabel("from fragment")
    return _img(_png(fig), f"fragment transition density over {len(recs)} episodes ({d['transitions']} transitions)")


def query_keys_html(run: Path, paths: list[Path]) -> str:
    from analyses import query_keys as Q
    from analyses.records_io import checkpoint_of, library_of
    recs = _records(paths)
    if recs[0]["attrs"].get("controller") != "query":
        return ""
    lib = library_of(recs[0])
    mean, std = Q.key_stats(checkpoint_of(recs[0]))
    r = Q.query_keys(recs, lib, mean, std)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 4))
    ax.scatter(*r["keys_2d"].T, s=8, c="0.7", label="fragment keys")
    for q, s in zip(r["queries_2d"], r["selected_2d"]):
        ax.scatter(*np.asarray(q).T, s=6, c="tab:blue", alpha=0.5)
        ax.scatter(*np.asarray(s).T, s=10, c="tab:red")
    ax.set_title(f"fragments selected {r['fragments_selected']}", fontsize=8)
    return _img(_png(fig), "PCA of query actions (blue), fragment keys (grey) and selected keys (red)")


def view3d_html(run: Path, paths: list[Path]) -> str:
    from analyses.view3d import episode_cloud, render_png, trajectory
    rec = _records(paths[:1])[0]
    if "depth" not in rec["steps"]:
        return ""
    P, C = episode_cloud(rec, every=max(1, len(rec["steps"]["reward"]) // 8))
    with tempfile.TemporaryDirectory() as d:
        png = render_png(P, C, Path(d) / "v.png", path_points=trajectory(rec), width=560, height=360)
        import base64
        src = "data:image/png;base64," + base64.b64encode(png.read_bytes()).decode()
    return _img(src, f"3-D: points lifted from the recorded depth (RGB) and the root's path, episode {rec['attrs']['seed']}")


for _hook in (decisions_html, saliency_html, transitions_html, query_keys_html, view3d_html):
    if _hook not in SECTION_HOOKS:
        SECTION_HOOKS.append(_hook)
