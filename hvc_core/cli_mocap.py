"""`hvc mocap …`: import BVH clips (with a guessed or given joint mapping), mirror them, list
and show the clip library."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hvc_core.cli import CliError, _print_table, print_result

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
    from hvc_core.mocap.clip_library import LibraryError, load_library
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
    return _write_clips(args, library, new, ids, "clip(s)")


def _write_clips(args, library: dict, new: dict, ids: list[str], what: str) -> int:
    """Add the new clips to the library file and print their rows (`ids` in order)."""
    from hvc_core.mocap.clip_library import save_library
    library.update(new)
    save_library(args.clip_library, library)
    rows = [new[i].summary() for i in ids]
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        _print_table(rows, _CLIP_COLS)
        print(f"{len(rows)} {what} written to {args.clip_library} ({len(library)} in the library)")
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
    return _write_clips(args, library, new, ids, "mirrored clip(s)")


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
    print_result(info, args.json, width=22, digits=None)
    return 0


def add_parsers(sub) -> None:
    from hvc_core.mocap.clip_library import DEFAULT_LIBRARY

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
