"""The `hvc` command line. Every subcommand has --help; --json where scripts read results."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import hvc_core  # noqa: F401  (chooses the GL backend before mujoco loads)

# refine-ll's search objectives (hvc_core.skills.refine.OBJECTIVES), listed here so the parser loads no torch
SEARCH_OBJECTIVES = ("reward", "heading_aligned", "heading_increment")


class CliError(Exception):
    """An error already phrased for the user (file, field, expectation)."""


def _print_table(rows: list[dict], cols: list[str]) -> None:
    widths = {c: max(len(c), *(len(str(r.get(c, ""))) for r in rows)) if rows else len(c) for c in cols}
    print("  ".join(c.ljust(widths[c]) for c in cols))
    for r in rows:
        print("  ".join(str(r.get(c, "")).ljust(widths[c]) for c in cols))


MAPPING_FORMAT = """\
A mapping file has one 'bvh_joint humanoid_body' pair per line ('#' starts a comment). The
joint for a body is the BVH joint whose bone starts where the body does (the hip joint for
lfemur, the knee for ltibia); 'root' must be mapped, at least 6 bodies in all. The bodies:
  root                      pelvis
  lfemur ltibia lfoot ltoes left hip, knee, ankle, toes (r… for the right leg)
  upperback thorax          spine half way to the chest; chest, where the arms leave it
  upperneck head            neck; head
  lhumerus lradius lwrist   left shoulder, elbow, wrist (r… for the right arm)
Every line this command writes is a guess from the hierarchy's structure, with a comment
saying what the joint was taken for; check them, edit, and import:
  hvc mocap mapping dance.bvh --out dance_map.txt
  hvc mocap import dance.bvh --library lib.h5 --mapping dance_map.txt
"""

_CLIP_COLS = ["id", "category", "frames", "duration_s", "cyclic", "fit_error_mean_m", "fit_error_max_m"]


# --- mocap ---------------------------------------------------------------------------------
def cmd_mocap_import(args) -> int:
    from tqdm import tqdm

    from hvc_core.mocap.bvh import BvhError
    from hvc_core.mocap.importer import ClipImporter, collect_bvh_paths, read_manifest
    from hvc_core.mocap.clip_library import LibraryError, load_library, save_library
    from hvc_core.mocap.mapping import MappingError, load_mapping

    paths = collect_bvh_paths(args.inputs)
    if not paths:
        raise CliError(f"no BVH files found in {' '.join(args.inputs)}")
    for p in paths:
        if not p.is_file():
            raise CliError(f"{p}: file not found (expected a BVH file)")
    try:
        mapping = load_mapping(args.mapping) if args.mapping else None
        library = load_library(args.clip_library)
    except (MappingError, LibraryError) as e:
        raise CliError(str(e)) from None
    ids = [p.stem for p in paths]
    dup_in_args = sorted({i for i in ids if ids.count(i) > 1})
    if dup_in_args:
        raise CliError(f"clip ids {dup_in_args} are given more than once")
    if args.mirror:
        from hvc_core.mocap.mirror import mirror_id
        ids = [j for i in ids for j in (i, mirror_id(i))]
        twice = sorted({i for i in ids if ids.count(i) > 1})
        if twice:
            raise CliError(f"with --mirror, clip ids {twice} would be written twice (a file and another's mirror)")
    existing = [i for i in ids if i in library]
    if existing and not args.overwrite:
        raise CliError(f"{args.clip_library}: clip ids {existing} already exist (use --overwrite to replace them)")
    importer = ClipImporter(mapping)
    manifests: dict[Path, dict] = {}
    new = {}
    for p in tqdm(paths, desc="import", unit="clip", disable=args.json or not sys.stderr.isatty(), file=sys.stderr):
        folder = p.resolve().parent
        if folder not in manifests:
            manifests[folder] = read_manifest(folder)
        try:
            category = manifests[folder].get(p.stem, "")
            clips = importer.import_mirrored(p, category) if args.mirror else (importer.import_file(p, category),)
        except (BvhError, MappingError, ValueError) as e:
            raise CliError(f"{e} (library {args.clip_library} left unchanged)") from None
        new.update((c.id, c) for c in clips)
    library.update(new)
    save_library(args.clip_library, library)
    rows = [new[i].summary() for i in ids]
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        _print_table(rows, _CLIP_COLS)
        print(f"{len(rows)} clip(s) written to {args.clip_library} ({len(library)} in the library)")
    return 0


def _open_clip_library(path: str):
    """An existing clip library, or the one-line CLI error naming the file."""
    from hvc_core.mocap.clip_library import LibraryError, load_library
    if not Path(path).exists():
        raise CliError(f"{path}: library file not found")
    try:
        return load_library(path)
    except LibraryError as e:
        raise CliError(str(e)) from None


def cmd_mocap_mirror(args) -> int:
    """Add the left–right mirror `<id>_mirror` of clips already in a library."""
    from hvc_core.mocap.clip_library import save_library
    from hvc_core.mocap.mirror import ClipMirror, mirror_id
    library = _open_clip_library(args.clip_library)
    missing = [c for c in args.clips if c not in library]
    if missing:
        raise CliError(f"{args.clip_library}: no clip {missing[0]!r} (have: {', '.join(sorted(library))})")
    ids = [mirror_id(c) for c in dict.fromkeys(args.clips)]
    both = sorted(set(ids) & set(args.clips))
    if both:
        raise CliError(f"clips {both} are given together with their mirrors; give one of each pair")
    existing = [i for i in ids if i in library]
    if existing and not args.overwrite:
        raise CliError(f"{args.clip_library}: clip ids {existing} already exist (use --overwrite to replace them)")
    mirror = ClipMirror()
    new = {}
    for c in dict.fromkeys(args.clips):
        m = mirror.mirror_clip(library[c])
        new[m.id] = m
    library.update(new)
    save_library(args.clip_library, library)
    rows = [new[i].summary() for i in ids]
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        _print_table(rows, _CLIP_COLS)
        print(f"{len(rows)} mirrored clip(s) written to {args.clip_library} ({len(library)} in the library)")
    return 0


def cmd_mocap_mapping(args) -> int:
    """Write a starting joint mapping for a BVH file's hierarchy (to --out, else stdout)."""
    from hvc_core.io import write_text_atomic
    from hvc_core.mocap.bvh import BvhError, parse_bvh
    from hvc_core.mocap.mapping import MappingError, check_mapping
    from hvc_core.mocap.mapping_guess import MAPPED_BODIES, as_mapping, guess_mapping, mapping_text

    if args.out and Path(args.out).exists() and not args.overwrite:
        raise CliError(f"{args.out}: file exists (an edited mapping?); use --overwrite to replace it")
    try:
        bvh = parse_bvh(args.bvh)
        guesses = guess_mapping(bvh)
        check_mapping(as_mapping(guesses), bvh.names, MAPPED_BODIES, args.bvh)
    except (BvhError, MappingError) as e:
        raise CliError(str(e)) from None
    text = mapping_text(guesses, args.bvh)
    if not args.out:
        print(text, end="")
        return 0
    write_text_atomic(args.out, text)
    mapped = sum(1 for g in guesses if g.joint)
    print(f"{mapped} of {len(MAPPED_BODIES)} humanoid bodies mapped in {args.out}; check its lines, then:\n"
          f"  hvc mocap import {args.bvh} --library <library.h5> --mapping {args.out}")
    return 0


def cmd_mocap_list(args) -> int:
    lib = _open_clip_library(args.clip_library)
    rows = [lib[k].summary() for k in sorted(lib)]
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        _print_table(rows, _CLIP_COLS)
    return 0


def cmd_mocap_show(args) -> int:
    from hvc_core.mocap.clip_library import LibraryError, load_library
    try:
        lib = load_library(args.clip_library)
    except LibraryError as e:
        raise CliError(str(e)) from None
    if args.clip not in lib:
        raise CliError(f"{args.clip_library}: no clip {args.clip!r} (have: {', '.join(sorted(lib))})")
    clip = lib[args.clip]
    info = clip.summary() | {"source_frames": list(clip.source_frames),
                             "cycle_displacement_m": [round(float(x), 4) for x in clip.cycle_displacement]}
    if args.video:
        from hvc_core.mocap.playback import playback_frames, write_video
        write_video(args.video, playback_frames(clip, loops=args.loops), clip.frame_rate)
        info["video"] = str(args.video)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        for k, v in info.items():
            print(f"{k:22s} {v}")
    return 0


# --- bench ---------------------------------------------------------------------------------
def _print_result(res: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:34s} {v:.3f}" if isinstance(v, float) else f"{k:34s} {v}")


def cmd_bench_env(args) -> int:
    from hvc_core.bench.env_bench import bench_env
    _print_result(bench_env(steps=args.steps, vision_steps=args.vision_steps, seed=args.seed), args.json)
    return 0


def cmd_app(args) -> int:
    import os
    app = Path(__file__).resolve().parent.parent / "app" / "main.py"
    if not app.is_file():
        raise CliError(f"{app}: dashboard not found (run hvc from a checkout of the repository)")
    runs = Path(args.runs).resolve()
    if not runs.is_dir():
        raise CliError(f"{runs}: runs folder not found")
    cmd = [sys.executable, "-m", "streamlit", "run", str(app), "--server.address", args.address,
           "--server.port", str(args.port), "--server.headless", "true", "--browser.gatherUsageStats", "false",
           "--client.toolbarMode", "minimal",
           "--", "--runs", str(runs)]
    print(f"hvc dashboard on http://{args.address}:{args.port} (runs: {runs})", flush=True)
    # This process becomes the server, so a signal to `hvc app` (Ctrl-C, SIGTERM) stops it and
    # leaves no orphaned server behind.
    os.execve(sys.executable, cmd, dict(os.environ, HVC_RUNS_DIR=str(runs)))


def _run(argv: list[str]) -> int:
    """Run one hvc command from its command line (its defaults are the parser's)."""
    args = build_parser().parse_args(argv)
    return args.func(args)


def cmd_demo(args) -> int:
    """The main job on the embedded default: clip library, env benchmark, shipped skills
    evaluated, fragment library built, a rollout video, and how to open the dashboard."""
    from hvc_core.mocap.clip_library import DEFAULT_LIBRARY
    from hvc_core.skills.zoo import STANDARD_SKILLS, ZOO_DIR, zoo_entries

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"== shipped clip library ({DEFAULT_LIBRARY.name}) ==")
    _run(["mocap", "list", "--library", str(DEFAULT_LIBRARY)])
    print("\n== hvc bench env ==")
    _run(["bench", "env", "--steps", str(args.steps), "--vision-steps", str(args.vision_steps)])
    zoo = dict(zoo_entries())
    if not zoo:
        print(f"\n(no shipped skills in {ZOO_DIR})")
        return 0
    print("\n== shipped skills, held-out start times (hvc eval-ll --zoo) ==")
    _run(["eval-ll", "--zoo", "--episodes", str(args.episodes)])
    clips = [zoo[n] for n in STANDARD_SKILLS if n in zoo]
    print("\n== control fragments (hvc fragments build) ==")
    _run(["fragments", "build", "--skills", *[str(p) for p in clips], "--length", "3",
          "--out", str(out / "fragments.json")])
    if "run" in zoo:
        from analyses.skills import rollout
        from hvc_core.mocap.playback import write_video
        import numpy as np
        from hvc_core.skills.tracker import load_policy, make_env
        start = int(make_env(load_policy(zoo["run"])[1], "eval").start_frames[0])  # as the table: held out
        r = rollout(zoo["run"], start, max_steps=90)
        frames = [np.concatenate([a, b], axis=1) for a, b in zip(r["reference_frames"], r["physics_frames"])]
        write_video(out / "run_rollout.mp4", frames, r["clip"].frame_rate)
        print(f"\nrollout video (reference | physics) of the run skill from held-out start {start}: "
              f"{out / 'run_rollout.mp4'} ({r['steps']} steps{', fell' if r['fell'] else ''})")
        from analyses.skills import cache_dir, skill_view
        skill_view(zoo["run"], 0)  # the Skills page's first view, rendered ahead into the disk cache
        print(f"Skills page's first view (zoo/run from frame 0) rendered into {cache_dir() / 'skills'}")
    from hvc_core.highlevel.demo import demo_high_level
    report = demo_high_level(out, episodes=args.hl_episodes)
    if report:
        print(f"\nreport: {report['html']}" + (f"  (PDF: {report['pdf']})" if "pdf" in report else ""))
    print("\nOpen the dashboard with:  .venv/bin/hvc app   (then http://127.0.0.1:8501)")
    return 0


def cmd_bench_refine(args) -> int:
    from hvc_core.bench.refine_bench import bench_refine
    from hvc_core.skills.zoo import ZOO_DIR, zoo_entries
    if not (ZOO_DIR / f"{args.skill}.pt").is_file():
        raise CliError(f"--skill {args.skill}: no such shipped skill in {ZOO_DIR} "
                       f"(shipped: {', '.join(name for name, _ in zoo_entries())})")
    _print_result(bench_refine(skill=args.skill, states=args.states, search_iterations=args.search_iterations,
                               objective=args.objective, horizon=args.horizon), args.json)
    return 0


def cmd_bench_train(args) -> int:
    from hvc_core.bench.train_bench import bench_train
    _print_result(bench_train(ray_seconds=args.ray_seconds), args.json)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from hvc_core.mocap.clip_library import DEFAULT_LIBRARY

    p = argparse.ArgumentParser(prog="hvc", description="Hierarchical visuomotor control of simulated humanoids.")
    sub = p.add_subparsers(dest="command", required=True)

    mocap = sub.add_parser("mocap", help="motion capture: import BVH clips, list and show the clip library")
    msub = mocap.add_subparsers(dest="mocap_command", required=True)
    imp = msub.add_parser("import", help="retarget BVH files onto the humanoid and add them to a clip library")
    imp.add_argument("inputs", nargs="+", help="BVH files or folders of BVH files")
    imp.add_argument("--library", dest="clip_library", required=True, help="clip library file (HDF5) to create or extend")
    imp.add_argument("--mapping", help="file of 'bvh_joint humanoid_body' lines (default: the CMU mapping)")
    imp.add_argument("--overwrite", action="store_true", help="replace clips whose id already exists")
    imp.add_argument("--mirror", action="store_true",
                     help="also add each clip's left-right mirror, <id>_mirror (fit error against the mirrored BVH)")
    imp.add_argument("--json", action="store_true", help="print a JSON list of the imported clips")
    imp.set_defaults(func=cmd_mocap_import)
    mir = msub.add_parser("mirror", help="add the left-right mirror <id>_mirror of clips in a library",
                          description="Reflect clips of a library left<->right and add them as <id>_mirror. With no "
                                      "BVH at hand, a mirror's fit error is the original's plus its distance from the "
                                      "exact reflection (an upper bound); import with --mirror to measure it.")
    mir.add_argument("clips", nargs="+", help="clip ids")
    mir.add_argument("--library", dest="clip_library", required=True, help="clip library file (HDF5) to extend")
    mir.add_argument("--overwrite", action="store_true", help="replace mirrors that already exist")
    mir.add_argument("--json", action="store_true", help="print a JSON list of the mirrored clips")
    mir.set_defaults(func=cmd_mocap_mirror)
    mp = msub.add_parser("mapping", help="write a starting joint mapping for a BVH file from another skeleton",
                         formatter_class=argparse.RawDescriptionHelpFormatter, epilog=MAPPING_FORMAT)
    mp.add_argument("bvh", help="BVH file whose hierarchy to map")
    mp.add_argument("--out", help="mapping file to write (default: print it)")
    mp.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    mp.set_defaults(func=cmd_mocap_mapping)
    lst = msub.add_parser("list", help="table of the clips in a library")
    lst.add_argument("--library", dest="clip_library", default=str(DEFAULT_LIBRARY),
                     help="clip library (default: the shipped one)")
    lst.add_argument("--json", action="store_true")
    lst.set_defaults(func=cmd_mocap_list)
    show = msub.add_parser("show", help="details of one clip, optionally a video of its kinematic playback")
    show.add_argument("clip", help="clip id")
    show.add_argument("--library", dest="clip_library", default=str(DEFAULT_LIBRARY))
    show.add_argument("--video", help="write an MP4 of the reference played on the humanoid")
    show.add_argument("--loops", type=int, default=3, help="cycles to play for cyclic clips")
    show.add_argument("--json", action="store_true")
    show.set_defaults(func=cmd_mocap_show)

    from hvc_core.cli_skills import add_parsers as add_skill_parsers
    add_skill_parsers(sub)
    app = sub.add_parser("app", help="start the Streamlit dashboard (bound to 127.0.0.1 unless asked)")
    app.add_argument("--port", type=int, default=8501)
    app.add_argument("--runs", default="runs", help="runs folder to show (default: runs)")
    app.add_argument("--address", default="127.0.0.1", help="bind address (default 127.0.0.1; 0.0.0.0 exposes it)")
    app.set_defaults(func=cmd_app)

    demo = sub.add_parser("demo", help="main job on the shipped defaults: clip table and env benchmark")
    demo.add_argument("--steps", type=int, default=1000)
    demo.add_argument("--vision-steps", type=int, default=100)
    demo.add_argument("--episodes", type=int, default=5, help="evaluation episodes per shipped skill")
    demo.add_argument("--out", default="runs/demo", help="where the fragment library and video go")
    demo.add_argument("--hl-episodes", type=int, default=3, help="recorded evaluation episodes per shipped agent")
    demo.set_defaults(func=cmd_demo)

    bench = sub.add_parser("bench", help="throughput benchmarks (ratios measured in one run)")
    bsub = bench.add_subparsers(dest="bench_command", required=True)
    benv = bsub.add_parser("env", help="env step vs raw mj_step vs dm_control, proprioceptive and vision")
    benv.add_argument("--steps", type=int, default=1000, help="control steps per proprioceptive loop")
    benv.add_argument("--vision-steps", type=int, default=100, help="control steps per vision loop")
    benv.add_argument("--seed", type=int, default=0)
    benv.add_argument("--json", action="store_true")
    benv.set_defaults(func=cmd_bench_env)
    btr = bsub.add_parser("train", help="actor env steps/s vs learner transitions/s, and Ray scaling 2 vs 1 actors")
    btr.add_argument("--ray-seconds", type=float, default=12.0, help="seconds per Ray throughput measurement")
    btr.add_argument("--json", action="store_true")
    btr.set_defaults(func=cmd_bench_train)
    bref = bsub.add_parser("refine", help="refine-ll's labelled states/s in process and as 1 and 2 Ray labellers, "
                                          "and its regression's labels/s")
    bref.add_argument("--skill", default="run", help="shipped skill whose policy drives (default run)")
    bref.add_argument("--states", type=int, default=40, help="labelled states per labeller per measurement")
    bref.add_argument("--search-iterations", type=int, default=2, help="L-BFGS-B iterations per state")
    bref.add_argument("--objective", choices=SEARCH_OBJECTIVES, default="reward", help="what the search maximises")
    bref.add_argument("--horizon", type=int, default=1, help="steps each candidate is scored over")
    bref.add_argument("--json", action="store_true")
    bref.set_defaults(func=cmd_bench_refine)
    from hvc_core.cli_tasks import add_parsers as add_task_parsers
    add_task_parsers(sub, bsub, CliError)
    from hvc_core.cli_highlevel import add_bench_parser, add_parsers as add_highlevel_parsers
    add_highlevel_parsers(sub, CliError)
    add_bench_parser(bsub)
    from hvc_core.cli_analyses import add_parsers as add_analyse_parsers
    add_analyse_parsers(sub, CliError)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except CliError as e:
        print(f"hvc: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
