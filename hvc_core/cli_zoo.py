"""What is built from trained skills: `hvc fragments …` (control-fragment libraries),
`hvc transitions cut` (the switching controller's graph with measured cuts) and `hvc zoo …`
(the shipped skills) (kept beside cli.py, which wires them in)."""
from __future__ import annotations

import json
from pathlib import Path

from hvc_core.cli import CliError, _print_table


def cmd_fragments_build(args) -> int:
    from hvc_core.runs.checkpoint import CheckpointError
    from hvc_core.skills.fragments import build_fragments, fragment_counts, save_fragments
    try:
        lib = build_fragments(args.skills, args.length, args.duplicate)
    except (CheckpointError, ValueError, KeyError) as e:
        raise CliError(str(e)) from None
    save_fragments(args.out, lib)
    counts = fragment_counts(lib)
    if args.json:
        print(json.dumps(counts, indent=2))
    else:
        print(f"{counts['total']} fragments of {args.length} steps written to {args.out}: {counts['per_clip']}")
    return 0


def cmd_fragments_list(args) -> int:
    from hvc_core.skills.fragments import fragment_counts, load_fragments
    try:
        counts = fragment_counts(load_fragments(args.file))
    except (FileNotFoundError, ValueError) as e:
        raise CliError(str(e)) from None
    if args.json:
        print(json.dumps(counts, indent=2))
    else:
        _print_table([{"clip": k, "fragments": v} for k, v in counts["per_clip"].items()], ["clip", "fragments"])
        print(f"total {counts['total']} (length {counts['length']} steps, duplicate ×{counts['duplicate']})")
    return 0


def cmd_transitions_cut(args) -> int:
    from hvc_core.io import write_json_atomic
    from hvc_core.runs.checkpoint import CheckpointError
    from hvc_core.skills.controllers import DEFAULT_TRANSITIONS, load_transitions
    from hvc_core.skills.cuts import CutSearchConfig, experts_along_graph, graph_with_measured_cuts

    def show(name, c):
        if not args.json:
            p = c["pose_matched"]
            print(f"{name:24s} exit {c['exit']:3d} entry {c['entry']:3d}  survived {c['survived']}/{c['switches']}"
                  f"   (pose-matched exit {p['exit']} entry {p['entry']}: {p['survived']}/{p['switches']})", flush=True)
    source, lib = args.transitions or DEFAULT_TRANSITIONS, args.clip_library or ""
    try:
        graph = load_transitions(source)
        cfg = CutSearchConfig(screen_starts=args.screen_starts)
        out = graph_with_measured_cuts(graph, args.experts, lib, cfg, on_cut=show, chained=args.chained)
    except (CheckpointError, FileNotFoundError, ValueError, KeyError) as e:
        raise CliError(str(e)) from None
    write_json_atomic(args.out, out, sort_keys=False)
    before = experts_along_graph(source, args.experts, args.episodes, lib)
    after = experts_along_graph(args.out, args.experts, args.episodes, lib)
    summary = {"episodes": args.episodes, "experts_fraction_tracked_before": before["fraction_tracked"],
               "experts_fraction_tracked_after": after["fraction_tracked"], "segments_after": after.get("segments", {})}
    if args.json:
        print(json.dumps({"cuts": out["cuts"], **summary}, indent=2))
    else:
        print(f"transition graph with measured cuts written to {args.out}")
        print(f"the skills switching along it (held-out starts, {args.episodes} episodes): fraction tracked "
              f"{before['fraction_tracked']:.3f} with the input's cuts -> {after['fraction_tracked']:.3f}")
    return 0


def cmd_zoo_export(args) -> int:
    from hvc_core.runs.checkpoint import CheckpointError
    from hvc_core.skills.zoo import export_skill
    try:
        path = export_skill(args.run, args.name)
    except CheckpointError as e:
        raise CliError(str(e)) from None
    print(f"{args.run} -> {path} ({path.stat().st_size // 1024} KiB)")
    return 0


def cmd_zoo_mirror(args) -> int:
    """Write the left–right mirror of a single-clip skill into the zoo (no training)."""
    from hvc_core.mocap.clip_library import DEFAULT_LIBRARY
    from hvc_core.runs.checkpoint import CheckpointError
    from hvc_core.skills.mirrored import save_mirrored_skill
    from hvc_core.skills.zoo import ZOO_DIR
    if not (args.name or args.out):
        raise CliError("give --name (a zoo skill) or --out (a checkpoint path)")
    out = Path(args.out) if args.out else ZOO_DIR / f"{args.name}.pt"
    if out.exists() and not args.overwrite:
        raise CliError(f"{out}: already exists (use --overwrite to replace it)")
    library = Path(args.clip_library) if args.clip_library else DEFAULT_LIBRARY
    try:
        path = save_mirrored_skill(args.skill, out, library)
    except (CheckpointError, KeyError, ValueError, FileNotFoundError) as e:
        raise CliError(str(e).strip("'\"")) from None
    print(f"{args.skill} mirrored -> {path} ({path.stat().st_size // 1024} KiB)")
    return 0


def cmd_zoo_report(args) -> int:
    from analyses.zoo import markdown_table
    print(markdown_table(args.runs))
    return 0


def add_parsers(sub) -> None:
    """The fragment, transition-graph and zoo commands under the top-level subparsers `sub`."""
    frag = sub.add_parser("fragments", help="control-fragment libraries cut from single-clip skills")
    fsub = frag.add_subparsers(dest="fragments_command", required=True)
    fb = fsub.add_parser("build", help="cut skills into fragments of k control steps with feature keys")
    fb.add_argument("--skills", nargs="+", required=True, help="run folders or checkpoints of single-clip skills")
    fb.add_argument("--length", type=int, default=3, help="fragment length k in control steps (default 3 = 0.09 s)")
    fb.add_argument("--duplicate", type=int, default=1, help="redundant copies of every fragment")
    fb.add_argument("--out", required=True, help="fragment library file (JSON)")
    fb.add_argument("--json", action="store_true")
    fb.set_defaults(func=cmd_fragments_build)
    fl = fsub.add_parser("list", help="fragment count per clip and in total")
    fl.add_argument("file")
    fl.add_argument("--json", action="store_true")
    fl.set_defaults(func=cmd_fragments_list)

    trn = sub.add_parser("transitions", help="the switching controller's transition graph")
    tsub = trn.add_subparsers(dest="transitions_command", required=True)
    tcut = tsub.add_parser("cut", help="measure where the single-clip skills survive each switch; write the cuts")
    tcut.add_argument("--experts", default="zoo", help="'zoo' or a folder of <behaviour>.pt (default zoo)")
    tcut.add_argument("--transitions", help="transition-graph file to start from (default: the shipped one)")
    tcut.add_argument("--library", dest="clip_library", help="clip library (default: the shipped one)")
    tcut.add_argument("--out", required=True, help="transition-graph file to write (the input plus 'cuts')")
    tcut.add_argument("--chained", action="store_true",
                      help="also enter each segment through the permitted switches into it, at the input's cuts")
    tcut.add_argument("--screen-starts", type=int, default=2, help="starts per way in when screening a pair (default 2)")
    tcut.add_argument("--episodes", type=int, default=34,
                      help="held-out episodes to evaluate the skills switching along the input and output graphs")
    tcut.add_argument("--json", action="store_true")
    tcut.set_defaults(func=cmd_transitions_cut)

    zoo = sub.add_parser("zoo", help="the shipped skill zoo")
    zsub = zoo.add_subparsers(dest="zoo_command", required=True)
    zex = zsub.add_parser("export", help="copy a run's latest policy (no replay, no optimizer) into the zoo")
    zex.add_argument("run", help="run folder or checkpoint")
    zex.add_argument("--name", required=True, help="skill name in the zoo, e.g. run")
    zex.set_defaults(func=cmd_zoo_export)
    zmi = zsub.add_parser("mirror", help="add the left-right mirror of a single-clip skill to the zoo (no training)",
                          description="Wrap a single-clip skill with the mirror maps of its observation and action; "
                                      "the result tracks the clip's <id>_mirror, which the library must hold "
                                      "(hvc mocap mirror <id> --library L).")
    zmi.add_argument("skill", help="skill checkpoint or run folder, e.g. hvc_core/data/skills/jump_13_11.pt")
    zmi.add_argument("--name", help="name of the mirror in the zoo, e.g. jump_13_11_mirror")
    zmi.add_argument("--library", dest="clip_library", help="clip library holding the mirrored clip (default: the shipped one)")
    zmi.add_argument("--out", help="checkpoint to write instead of the zoo's <name>.pt")
    zmi.add_argument("--overwrite", action="store_true", help="replace a zoo skill of that name")
    zmi.set_defaults(func=cmd_zoo_mirror)
    zrep = zsub.add_parser("report", help="markdown table of skill runs: reached metrics, steps, time, curve")
    zrep.add_argument("runs", nargs="+", help="skill run folders")
    zrep.set_defaults(func=cmd_zoo_report)
