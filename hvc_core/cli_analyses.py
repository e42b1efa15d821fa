"""`hvc analyse <name> <run folders or record files…>`: the workbench's analyses of evaluation
records (kept beside cli.py, which wires it in). Figures are rendered with numpy and written
by imageio; every --out folder gets a summary.json with the records' provenance. Three take
no records but re-simulate (cli_resim.py): `switches` (survival by skill pair), `switch
SOURCE DEST` (one switch, a video with --out) and `steering` (the steerable controller's
turn against its input); `occlusion` re-runs the records' episodes closed loop with the
salient region of every frame occluded (analyses/occlusion.py)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from analyses.images import heatmap, scatter, upscale, write_png
from hvc_core.cli import CliError

ANALYSES = ("saliency", "transitions", "query_keys", "decisions", "view3d", "ablations", "comparison", "switches",
            "switch", "steering", "occlusion")
SWITCH_ANALYSES = ("switches", "switch")
SWITCH_OPTIONS = ("fragments", "trials", "follow", "dest", "seed")
OCCLUSION_OPTIONS = ("fraction", "seed")


# --- output helpers ----------------------------------------------------------------------------
def jsonable(x):
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def _name(rec: dict) -> str:
    return f"{Path(rec['path']).parent.parent.name}_{rec['attrs'].get('seed', Path(rec['path']).stem)}"


# --- the analyses --------------------------------------------------------------------------------
def _saliency(records, args, out: Path | None) -> dict:
    import torch
    from analyses import saliency as S
    from analyses.records_io import agent_of, one_checkpoint
    torch.set_num_threads(1)
    one_checkpoint(records)
    agent = agent_of(records[0])
    res = S.saliency_set(agent, records, method=args.method, target=args.target,
                         clip_percentile=args.clip_percentile)
    rows = []
    for rec, r in zip(records, res):
        rows.append({"record": rec["path"], "seed": rec["attrs"].get("seed"), "decisions": len(r["steps"]),
                     "mean_saliency": float(r["maps"].mean()) if len(r["maps"]) else 0.0,
                     "rebuild_log_prob_error": float(np.abs(r["log_prob"] - rec["decisions"]["log_prob"]).max())
                     if len(r["steps"]) else 0.0})
        if out is not None and len(r["maps"]):
            name = _name(rec)
            np.savez_compressed(out / f"saliency_{name}.npz", maps=r["maps"], raw=r["raw"], steps=r["steps"])
            frames = rec["steps"]["frame"]
            tiles = [np.concatenate([frames[t], S.overlay(frames[t], m)], 1) for t, m in zip(r["steps"], r["maps"])]
            tiles = tiles[:16] + [np.zeros_like(tiles[0])] * (-len(tiles[:16]) % 4)
            grid = np.concatenate([np.concatenate(tiles[i:i + 4], 1) for i in range(0, len(tiles), 4)], 0)
            write_png(out / f"saliency_{name}.png", upscale(grid, 2))
            S.saliency_video(rec, r["maps"], out / f"saliency_{name}.mp4", steps=r["steps"])
    return {"method": args.method, "target": args.target, "clip": res[0]["clip"], "norm": res[0]["norm"],
            "clip_percentile": args.clip_percentile, "log_prob_of": res[0]["log_prob_of"], "records": rows}


def _one_library(records) -> dict:
    from analyses.records_io import AnalysisInputError, library_of
    first = records[0]["attrs"].get("fragments_sha256", "")
    for r in records[1:]:
        if r["attrs"].get("fragments_sha256", "") != first:
            raise AnalysisInputError(f"{r['path']}: made with another fragment library than {records[0]['path']}")
    return library_of(records[0])


def _transitions(records, args, out: Path | None) -> dict:
    from analyses import transitions as T
    for r in records:
        T.decided_fragments(r)  # other controllers are refused before their library is looked for
    lib = _one_library(records)
    d = T.transition_density(records, lib)
    frags, counts = lib["fragments"], d["counts"]
    clip_of = np.array([frags[p]["clip"] for p in d["positions"]])
    index_of = np.array([frags[p]["index"] for p in d["positions"]])
    src, dst = np.nonzero(counts)
    same = clip_of[src] == clip_of[dst]
    forward = same & (index_of[dst] == index_of[src] + 1)
    n = max(d["transitions"], 1)
    top = sorted(zip(src, dst), key=lambda sd: -counts[sd])[:10]
    series = {_name(r): T.fragment_timeseries(r, lib) for r in records}
    if out is not None:
        write_png(out / "transitions.png", heatmap(d["density"], 6, d["boundaries"], d["boundaries"]))
        np.savez_compressed(out / "transitions.npz", counts=counts, density=d["density"], order=d["order"])
        where = np.empty(len(frags), int)
        where[d["positions"]] = np.arange(len(frags))
        ids = {f["id"]: p for p, f in enumerate(frags)}
        for rec in records:
            s = series[_name(rec)]
            img = np.zeros((len(frags) + 2, len(rec["steps"]["reward"])))
            img[where[[ids[f] for f in s["fragment"]]], s["step"]] = 1.0  # rows: fragments in clip/time order
            img[-1, s["reward_steps"]] = 0.6  # reward events along the bottom
            write_png(out / f"timeseries_{_name(rec)}.png", heatmap(img, 4, d["boundaries"]))
    return {"fragments": len(frags), "transitions": d["transitions"],
            "within_clip_share": float(counts[src[same], dst[same]].sum() / n),
            "forward_in_clip_share": float(counts[src[forward], dst[forward]].sum() / n),
            "top": [{"from": d["order"][a], "to": d["order"][b], "count": int(counts[a, b])} for a, b in top],
            "clips": d["clips"], "usage": T.usage_table(records, lib),
            "timeseries": series}


def _query_keys(records, args, out: Path | None) -> dict:
    from analyses import query_keys as Q
    from analyses.records_io import checkpoint_of
    Q.check_query_records(records)
    lib = _one_library(records)
    mean, std = Q.key_stats(checkpoint_of(records[0]))
    r = Q.query_keys(records, lib, mean, std)
    if out is not None:
        queries = np.concatenate(r["queries_2d"]) if r["queries_2d"] else np.zeros((0, 2))
        selected = np.concatenate(r["selected_2d"]) if r["selected_2d"] else np.zeros((0, 2))
        write_png(out / "query_keys.png", scatter([(r["keys_2d"], (170, 170, 170)), (queries, (40, 90, 200)),
                                                   (selected, (220, 60, 30))]))
        np.savez_compressed(out / "query_keys.npz", keys_2d=r["keys_2d"], queries_2d=queries, selected_2d=selected,
                            components=r["components"])
    return {"fragments_selected": r["fragments_selected"], "explained_variance_ratio": r["explained_variance_ratio"],
            "queries": int(sum(len(q) for q in r["queries_2d"])),
            "keys_2d": r["keys_2d"], "queries_2d": r["queries_2d"], "selected_2d": r["selected_2d"]}


def _decisions(records, args, out: Path | None) -> dict:
    from analyses.decisions import decisions_over_time
    rows = []
    for rec in records:
        d = decisions_over_time(rec)
        rows.append({"record": rec["path"], "seed": rec["attrs"].get("seed"), "head": d["head"],
                     "decisions": len(d["step"]), "return": float(d["reward"].sum()),
                     **{k: d[k] for k in ("step", "action", "value", "entropy", "reward")}})
        shown = d.get("probs", d.get("candidate_q", d.get("mean")))
        if out is not None and shown is not None and len(shown):
            v = np.asarray(shown, float).T  # head outputs × decisions
            v = (v - v.min()) / (v.max() - v.min()) if v.max() > v.min() else np.zeros_like(v)
            write_png(out / f"decisions_{_name(rec)}.png", heatmap(v, 8))
    return {"records": rows}


def _view3d(records, args, out: Path | None) -> dict:
    from analyses.view3d import episode_cloud, render_png, trajectory, write_ply
    rows = []
    for rec in records:
        if "depth" not in rec["steps"]:
            raise ValueError(f"{rec['path']}: no recorded depth (a task without vision?)")
        P, C = episode_cloud(rec, every=max(1, len(rec["steps"]["reward"]) // 10))
        path = trajectory(rec)
        row = {"record": rec["path"], "points": int(len(P)), "bounds_min": P.min(0), "bounds_max": P.max(0),
               "path_length_m": float(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1).sum())}
        if out is not None:
            row["ply"] = str(write_ply(P, C, out / f"scene_{_name(rec)}.ply"))
            row["png"] = str(render_png(P, C, out / f"scene_{_name(rec)}.png", path_points=path))
        rows.append(row)
    return {"records": rows}


def _occlusion(records, args, out: Path | None) -> dict:
    """Per record: closed-loop runs unoccluded, salient-occluded and control-occluded; with
    --out, a PNG per record of the decision frames each run saw (rows: the conditions)."""
    import torch
    from analyses.occlusion import CONDITIONS, occlusion_check
    torch.set_num_threads(1)
    r = occlusion_check(None, records, fraction=0.1 if args.fraction is None else args.fraction,
                        seed=0 if args.seed is None else args.seed, keep_frames=out is not None)
    for rec, row in zip(records, r["records"]):
        frames = {c: row[c].pop("frames", None) for c in CONDITIONS}
        if out is not None:
            strips = [frames[c][np.asarray(row[c]["steps"], int)] for c in CONDITIONS]
            n = min(8, *(len(s) for s in strips))
            if n:
                write_png(out / f"occlusion_{_name(rec)}.png",
                          upscale(np.concatenate([np.concatenate(list(s[:n]), 1) for s in strips], 0), 2))
    return r


RUNNERS = {"saliency": _saliency, "transitions": _transitions, "query_keys": _query_keys, "decisions": _decisions,
           "view3d": _view3d, "occlusion": _occlusion}
SWEEP_ANALYSES = ("ablations", "comparison")


def _sweep_analysis(name: str, folders: list[str], out: Path | None) -> dict:
    """Curves (mean ± s.e. over seeds, against learner and env steps) and final IQMs with
    bootstrap CIs of each sweep folder."""
    from analyses.comparison import curves, final_scores, iqm_table, run_rows, sweep_groups
    res = {}
    for f in map(Path, folders):
        if not (f / "index.json").is_file():
            raise ValueError(f"{f}: not a sweep folder (no index.json; run `hvc sweep <spec>` first)")
        g = sweep_groups(f)
        res[f.name] = {"groups": {k: [p.name for p in v] for k, v in g.items()},
                       "curves_learner_steps": curves(g, "episode_return", "learner_steps").to_dict("records"),
                       "curves_env_steps": curves(g, "episode_return", "env_steps").to_dict("records"),
                       "final_iqm": iqm_table(final_scores(g)).to_dict("records"), "runs": run_rows(f)}
        if out is not None:
            from analyses.report import grouped_curves_figure
            for x in ("learner_steps", "env_steps"):
                grouped_curves_figure(g, "episode_return", x, f"{f.name}").savefig(out / f"{name}_{f.name}_{x}.png",
                                                                                  dpi=110, bbox_inches="tight")
    return {"sweeps": res}


def cmd_analyse(args) -> int:
    from analyses.records_io import load_records, provenance
    from analyses.saliency import METHODS, TARGETS
    if args.name not in ANALYSES:
        raise CliError(f"unknown analysis {args.name!r} (valid: {', '.join(ANALYSES)})")
    given = [f"--{o}" for o in SWITCH_OPTIONS if getattr(args, o) is not None
             and not (args.name == "occlusion" and o in OCCLUSION_OPTIONS)]
    if args.name == "steering":
        from hvc_core.cli_resim import cmd_steering
        return cmd_steering(args, [g for g in given if g not in ("--trials", "--seed")])
    if args.name not in SWITCH_ANALYSES and given:
        raise CliError(f"{', '.join(given)}: for the switches and switch analyses")
    if args.name != "occlusion" and args.fraction is not None:
        raise CliError("--fraction is for the occlusion analysis")
    if args.fraction is not None and not 0 < args.fraction <= 1:
        raise CliError(f"--fraction must be in (0, 1], got {args.fraction}")
    if args.name in SWITCH_ANALYSES:
        from hvc_core.cli_resim import cmd_switch
        return cmd_switch(args)
    if not args.inputs:
        raise CliError(f"hvc analyse {args.name}: give run folders or record files")
    if args.name != "saliency" and (args.method != "gradient" or args.target != "actor"):
        raise CliError("--method and --target are for the saliency analysis")
    if args.method not in METHODS:
        raise CliError(f"--method {args.method}: unknown (valid: {', '.join(METHODS)})")
    if args.target not in TARGETS:
        raise CliError(f"--target {args.target}: unknown (valid: {', '.join(TARGETS)})")
    if not 0 < args.clip_percentile <= 100:
        raise CliError(f"--clip-percentile must be in (0, 100], got {args.clip_percentile}")
    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and not out.is_dir():
        raise CliError(f"--out {out}: exists and is not a folder")
    if args.name in SWEEP_ANALYSES:
        try:
            if out is not None:
                out.mkdir(parents=True, exist_ok=True)
            result = _sweep_analysis(args.name, args.inputs, out)
        except (ValueError, FileNotFoundError, KeyError) as e:
            raise CliError(str(e).strip("'\"")) from None
        from analyses.records_io import git_commit
        summary = jsonable({"analysis": args.name, "provenance": {"commit": git_commit(), "sweeps": args.inputs},
                             **result})
        if out is not None:
            (out / "summary.json").write_text(json.dumps(summary, indent=2))
        print(json.dumps(summary, indent=2) if args.json else
              f"{args.name}: {len(result['sweeps'])} sweep(s)" + (f"; figures in {out}" if out else ""))
        return 0
    try:
        records = load_records(args.inputs)
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
        result = RUNNERS[args.name](records, args, out)
    except (ValueError, FileNotFoundError, KeyError) as e:
        raise CliError(str(e).strip("'\"")) from None
    summary = jsonable({"analysis": args.name, "provenance": provenance(records), **result})
    if out is not None:
        from hvc_core.io import atomic_path
        with atomic_path(out / "summary.json") as tmp:
            Path(tmp).write_text(json.dumps(summary, indent=2))
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        prov = summary["provenance"]
        print(f"{args.name}: {prov['episodes']} episodes from {len(prov['runs'])} run(s), commit {prov['commit'][:12]}")
        for k, v in summary.items():
            if k not in ("analysis", "provenance") and not isinstance(v, (list, dict)):
                print(f"  {k:<24} {v}")
        for row in summary.get("conditions", []) if args.name == "occlusion" else ():
            print(f"  {row['condition']:<8} mean return {row['mean_return']:.3f}, decisions changed "
                  f"{row['changed']}/{row['compared']}, mean |Δreturn| {row['mean_abs_return_change']:.3f}, "
                  f"mean log π drop {row['mean_logp_drop']:.4f}")
        if out is not None:
            print(f"  figures and summary.json in {out}")
    return 0


def add_parsers(sub) -> None:
    a = sub.add_parser("analyse", help="analyses of evaluation records: " + " | ".join(ANALYSES))
    a.add_argument("name", help=" | ".join(ANALYSES))
    a.add_argument("inputs", nargs="*", help="run folders (all of <run>/episodes/*.h5) or record files; "
                   "switch: SOURCE DEST fragment ids")
    a.add_argument("--json", action="store_true", help="print the summary as JSON")
    a.add_argument("--out", default=None, help="folder for figures (PNG, mp4), arrays (npz) and summary.json")
    a.add_argument("--method", default="gradient",
                   help="saliency: gradient | perturbation | integrated_gradients | smoothgrad")
    a.add_argument("--target", default="actor", help="saliency: actor (log π) | critic (V)")
    a.add_argument("--clip-percentile", type=float, default=99.0,
                   help="saliency: clip (and normalise) all maps at this percentile of their raw values")
    a.add_argument("--fragments", default=None,
                   help="switches, switch: the fragment library (default: the shipped one)")
    a.add_argument("--trials", type=int, default=None,
                   help="switches: source fragments per skill pair; steering: trials per input (default 8)")
    a.add_argument("--follow", type=int, default=None,
                   help="switches, switch: control steps followed after the switch (default 30)")
    a.add_argument("--dest", default=None, help="switches: dest fragment nearest by key | random (default nearest)")
    a.add_argument("--seed", type=int, default=None, help="switches, switch, steering, occlusion: seed (default 0)")
    a.add_argument("--fraction", type=float, default=None,
                   help="occlusion: share of each decision frame's pixels occluded (default 0.1)")
    a.set_defaults(func=cmd_analyse)
