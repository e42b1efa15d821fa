"""The analyses of `hvc analyse` that re-simulate instead of reading records: `switch
SOURCE DEST` and `switches` (cold fragment switches, analyses/switches.py) and `steering`
(the steerable controller's turn against its input, analyses/steering.py). cli_analyses.py
parses the command and hands these over."""
from __future__ import annotations

import json
from pathlib import Path

from analyses.images import heatmap, write_png
from hvc_core.cli import CliError
from hvc_core.cli_analyses import jsonable


def switch_analysis(args, out: Path | None) -> dict:
    """`switches`: survival matrix by skill pair (+ heatmaps); `switch S D`: one switch (+ video)."""
    from analyses import switches as W
    from hvc_core.skills.fragments import load_fragments
    path = W.resolve_library(args.fragments)
    follow = 30 if args.follow is None else args.follow
    seed = 0 if args.seed is None else args.seed
    if follow < 1:
        raise CliError(f"--follow must be at least 1, got {follow}")
    if args.name == "switches":
        if args.inputs:
            raise CliError(f"hvc analyse switches takes no run folders or records (got {' '.join(args.inputs)})")
        trials = 8 if args.trials is None else args.trials
        if trials < 1:
            raise CliError(f"--trials must be at least 1, got {trials}")
        dest = args.dest or "nearest"
        if dest not in W.DEST_CHOICES:
            raise CliError(f"--dest {dest}: unknown (valid: {', '.join(W.DEST_CHOICES)})")
        r = W.switch_survival(path, trials=trials, follow=follow, seed=seed, dest=dest)
        if out is not None:
            cells = 48
            write_png(out / "switch_survival.png", heatmap(r["survival"], cells))
            write_png(out / "switch_steps.png", heatmap(r["mean_steps"] / follow, cells))
        return r
    if args.trials is not None or args.dest is not None:
        raise CliError("--trials and --dest are for hvc analyse switches")
    if len(args.inputs) != 2:
        raise CliError(f"hvc analyse switch: give SOURCE and DEST fragment ids (got {len(args.inputs)} argument(s))")
    lib = load_fragments(path)
    ids = [W.check_fragment_id(lib, path, v, what) for what, v in zip(("source", "dest"), args.inputs)]
    r = W.simulate_switch(path, ids[0], ids[1], follow=follow, seed=seed, frames=out is not None)
    if out is not None:
        video = out / f"switch_{ids[0]}_{ids[1]}.mp4"
        W.switch_video(r, video)
        r["video"] = str(video)
    r.pop("frames", None)
    r["provenance"] = W.provenance(path, lib, follow=follow, seed=seed)
    return r


def cmd_steering(args, not_for_it: list[str]) -> int:
    """`steering`: yaw rate against the steering input (analyses/steering.py)."""
    from analyses.steering import steering_response
    if args.inputs or not_for_it or args.out or args.fraction is not None:
        extra = list(args.inputs) + not_for_it + (["--out"] if args.out else []) + (
            ["--fraction"] if args.fraction is not None else [])
        raise CliError(f"hvc analyse steering takes only --trials, --seed and --json (got {' '.join(extra)})")
    try:
        r = steering_response(trials=8 if args.trials is None else args.trials, seed=args.seed or 0)
    except ValueError as e:
        raise CliError(str(e)) from None
    if args.json:
        print(json.dumps(jsonable({"analysis": "steering", **r}), indent=2))
        return 0
    print(f"steering: {r['trials']} trials of up to {r['cycles']} gait cycles per input, {r['checkpoint']}")
    for row in r["rows"]:
        lo, hi = row["yaw_rate_ci95"]
        print(f"  u {row['u']:+.2f}: yaw rate {row['yaw_rate_rad_s']:+.3f} rad/s [{lo:+.3f}, {hi:+.3f}] "
              f"(trained {row['commanded_rad_s']:+.3f}), {row['speed_m_s']:.2f} m/s, fell {row['fell_fraction']:.2f}")
    print(f"  gain {r['fitted_gain']:.3f} rad/s per unit of u (trained {r['commanded_gain']:.3f})")
    return 0


def cmd_switch(args) -> int:
    if args.method != "gradient" or args.target != "actor":
        raise CliError("--method and --target are for the saliency analysis")
    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and not out.is_dir():
        raise CliError(f"--out {out}: exists and is not a folder")
    try:
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
        result = switch_analysis(args, out)
    except (ValueError, FileNotFoundError, KeyError) as e:
        raise CliError(str(e).strip("'\"")) from None
    summary = jsonable({"analysis": args.name, **result})
    if out is not None:
        from hvc_core.io import atomic_path
        with atomic_path(out / "summary.json") as tmp:
            Path(tmp).write_text(json.dumps(summary, indent=2))
    if args.json:
        print(json.dumps(summary, indent=2))
    elif args.name == "switches":
        p = summary["provenance"]
        print(f"switches: {p['trials']} trials per skill pair, {p['follow']} steps after the switch, dest "
              f"{p['dest']}, commit {p['commit'][:12]}")
        print("  survival (rows: source skill, columns: dest skill)")
        print("  " + " " * 12 + "".join(f"{c:>12}" for c in summary["cols"]))
        for name, row in zip(summary["rows"], summary["survival"]):
            print(f"  {name:<12}" + "".join(f"{v:>12.2f}" for v in row))
    else:
        s = summary
        print(f"switch {s['source']} ({s['source_skill']}, {s['source_clip']}, phase {s['source_phase']:.3f}) → "
              f"{s['dest']} ({s['dest_skill']}, {s['dest_clip']}, phase {s['dest_phase']:.3f}): "
              f"{s['steps']}/{s['follow']} steps after the switch, {'fell' if s['fell'] else 'did not fall'}"
              f" ({s['ended']})")
    if out is not None and not args.json:
        print(f"  figures and summary.json in {out}")
    return 0
