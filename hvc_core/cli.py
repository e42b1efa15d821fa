"""The `hvc` command line. Every subcommand has --help; --json where scripts read results."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import hvc_core  # noqa: F401  (chooses the GL backend before mujoco loads)


class CliError(Exception):
    """An error already phrased for the user (file, field, expectation)."""


def _print_table(rows: list[dict], cols: list[str]) -> None:
    widths = {c: max(len(c), *(len(str(r.get(c, ""))) for r in rows)) if rows else len(c) for c in cols}
    print("  ".join(c.ljust(widths[c]) for c in cols))
    for r in rows:
        print("  ".join(str(r.get(c, "")).ljust(widths[c]) for c in cols))


_CLIP_COLS = ["id", "category", "frames", "duration_s", "cyclic", "fit_error_mean_m", "fit_error_max_m"]


# --- mocap ---------------------------------------------------------------------------------
def cmd_mocap_import(args) -> int:
    from tqdm import tqdm

    from hvc_core.mocap.bvh import BvhError
    from hvc_core.mocap.importer import ClipImporter, collect_bvh_paths, read_manifest
    from hvc_core.mocap.library import LibraryError, load_library, save_library
    from hvc_core.mocap.mapping import MappingError, load_mapping

    paths = collect_bvh_paths(args.inputs)
    if not paths:
        raise CliError(f"no BVH files found in {' '.join(args.inputs)}")
    for p in paths:
        if not p.is_file():
            raise CliError(f"{p}: file not found (expected a BVH file)")
    try:
        mapping = load_mapping(args.mapping) if args.mapping else None
        library = load_library(args.library)
    except (MappingError, LibraryError) as e:
        raise CliError(str(e)) from None
    ids = [p.stem for p in paths]
    dup_in_args = sorted({i for i in ids if ids.count(i) > 1})
    if dup_in_args:
        raise CliError(f"clip ids {dup_in_args} are given more than once")
    existing = [i for i in ids if i in library]
    if existing and not args.overwrite:
        raise CliError(f"{args.library}: clip ids {existing} already exist (use --overwrite to replace them)")
    importer = ClipImporter(mapping)
    manifests: dict[Path, dict] = {}
    new = {}
    for p in tqdm(paths, desc="import", unit="clip", disable=args.json or not sys.stderr.isatty(), file=sys.stderr):
        folder = p.resolve().parent
        if folder not in manifests:
            manifests[folder] = read_manifest(folder)
        try:
            clip = importer.import_file(p, manifests[folder].get(p.stem, ""))
        except (BvhError, MappingError, ValueError) as e:
            raise CliError(f"{e} (library {args.library} left unchanged)") from None
        new[clip.id] = clip
    library.update(new)
    save_library(args.library, library)
    rows = [new[i].summary() for i in ids]
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        _print_table(rows, _CLIP_COLS)
        print(f"{len(rows)} clip(s) written to {args.library} ({len(library)} in the library)")
    return 0


def cmd_mocap_list(args) -> int:
    from hvc_core.mocap.library import LibraryError, load_library
    if not Path(args.library).exists():
        raise CliError(f"{args.library}: library file not found")
    try:
        lib = load_library(args.library)
    except LibraryError as e:
        raise CliError(str(e)) from None
    rows = [lib[k].summary() for k in sorted(lib)]
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        _print_table(rows, _CLIP_COLS)
    return 0


def cmd_mocap_show(args) -> int:
    from hvc_core.mocap.library import LibraryError, load_library
    try:
        lib = load_library(args.library)
    except LibraryError as e:
        raise CliError(str(e)) from None
    if args.clip not in lib:
        raise CliError(f"{args.library}: no clip {args.clip!r} (have: {', '.join(sorted(lib))})")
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
def cmd_bench_env(args) -> int:
    from hvc_core.bench.env_bench import bench_env
    res = bench_env(steps=args.steps, vision_steps=args.vision_steps, seed=args.seed)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:34s} {v:.3f}" if isinstance(v, float) else f"{k:34s} {v}")
    return 0


def cmd_demo(args) -> int:
    """The main job on the embedded default: the shipped clip library and the env benchmark."""
    from hvc_core.mocap.library import DEFAULT_LIBRARY
    print(f"== shipped clip library ({DEFAULT_LIBRARY.name}) ==")
    cmd_mocap_list(argparse.Namespace(library=str(DEFAULT_LIBRARY), json=False))
    print("\n== hvc bench env ==")
    return cmd_bench_env(argparse.Namespace(steps=args.steps, vision_steps=args.vision_steps, seed=0, json=False))


def build_parser() -> argparse.ArgumentParser:
    from hvc_core.mocap.library import DEFAULT_LIBRARY

    p = argparse.ArgumentParser(prog="hvc", description="Hierarchical visuomotor control of simulated humanoids.")
    sub = p.add_subparsers(dest="command", required=True)

    mocap = sub.add_parser("mocap", help="motion capture: import BVH clips, list and show the clip library")
    msub = mocap.add_subparsers(dest="mocap_command", required=True)
    imp = msub.add_parser("import", help="retarget BVH files onto the humanoid and add them to a clip library")
    imp.add_argument("inputs", nargs="+", help="BVH files or folders of BVH files")
    imp.add_argument("--library", required=True, help="clip library file (HDF5) to create or extend")
    imp.add_argument("--mapping", help="file of 'bvh_joint humanoid_body' lines (default: the CMU mapping)")
    imp.add_argument("--overwrite", action="store_true", help="replace clips whose id already exists")
    imp.add_argument("--json", action="store_true", help="print a JSON list of the imported clips")
    imp.set_defaults(func=cmd_mocap_import)
    lst = msub.add_parser("list", help="table of the clips in a library")
    lst.add_argument("--library", default=str(DEFAULT_LIBRARY), help="clip library (default: the shipped one)")
    lst.add_argument("--json", action="store_true")
    lst.set_defaults(func=cmd_mocap_list)
    show = msub.add_parser("show", help="details of one clip, optionally a video of its kinematic playback")
    show.add_argument("clip", help="clip id")
    show.add_argument("--library", default=str(DEFAULT_LIBRARY))
    show.add_argument("--video", help="write an MP4 of the reference played on the humanoid")
    show.add_argument("--loops", type=int, default=3, help="cycles to play for cyclic clips")
    show.add_argument("--json", action="store_true")
    show.set_defaults(func=cmd_mocap_show)

    demo = sub.add_parser("demo", help="main job on the shipped defaults: clip table and env benchmark")
    demo.add_argument("--steps", type=int, default=1000)
    demo.add_argument("--vision-steps", type=int, default=100)
    demo.set_defaults(func=cmd_demo)

    bench = sub.add_parser("bench", help="throughput benchmarks (ratios measured in one run)")
    bsub = bench.add_subparsers(dest="bench_command", required=True)
    benv = bsub.add_parser("env", help="env step vs raw mj_step vs dm_control, proprioceptive and vision")
    benv.add_argument("--steps", type=int, default=1000, help="control steps per proprioceptive loop")
    benv.add_argument("--vision-steps", type=int, default=100, help="control steps per vision loop")
    benv.add_argument("--seed", type=int, default=0)
    benv.add_argument("--json", action="store_true")
    benv.set_defaults(func=cmd_bench_env)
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
