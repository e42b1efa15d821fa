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


# --- low-level skills --------------------------------------------------------------------
INIT_FROM_CRITIC_WARMUP = 5000  # learner updates of critic-only training after --init-from
DEFAULT_TRAIN_STEPS = 200_000  # env steps of a new train-ll run without --steps


def _saved_run_config(run: str) -> dict:
    """The config a run was started with (its config.json), or {} for a new run."""
    path = Path(run) / "config.json"
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CliError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None


def train_config(args):
    """The SkillConfig a `train-ll` command line asks for. On --resume, the run's budget and
    schedule (steps, actors, evaluation/checkpoint/log intervals) carry on unless given again,
    so a bare `--resume` continues the run it was, not one with the default budget."""
    import dataclasses

    from hvc_core.skills.tracker import CONTROLLERS, SkillConfig

    if args.controller not in CONTROLLERS:
        raise CliError(f"--controller: expected one of {CONTROLLERS}, got {args.controller!r}")
    if args.controller == "clip" and not args.clip:
        raise CliError("--clip is required for --controller clip")
    if args.init_from and args.experts:
        raise CliError("--init-from starts from a trained policy; it does not go with --experts")
    saved = _saved_run_config(args.run) if args.resume else {}
    steps = args.steps if args.steps is not None else int(saved.get("steps", DEFAULT_TRAIN_STEPS))
    actors = args.actors if args.actors is not None else int(saved.get("system", {}).get("actors", 1))
    cfg = SkillConfig(controller=args.controller, clip=args.clip or "", library=args.clip_library or "",
                      transitions=args.transitions or "", steps=steps, seed=args.seed)
    cfg = dataclasses.replace(cfg, system=dataclasses.replace(cfg.system, actors=actors))
    if args.eta is not None:
        cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, eta=args.eta))
    if args.lr_actor is not None:
        if not args.lr_actor > 0:
            raise CliError(f"--lr-actor must be positive, got {args.lr_actor}")
        cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, lr_actor=args.lr_actor))
    if args.init_from:
        cfg = dataclasses.replace(cfg, init_from=args.init_from)
        if args.critic_warmup is None:  # a fresh critic must learn the policy's values before the actor moves
            args.critic_warmup = INIT_FROM_CRITIC_WARMUP
    if args.critic_warmup is not None:
        cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, critic_warmup=args.critic_warmup))
    if args.experts:
        if args.controller != "switching":
            raise CliError("--experts: only the switching controller is initialised from experts")
        cfg = dataclasses.replace(cfg, distill=dataclasses.replace(cfg.distill, experts=args.experts))
    if args.distill_iterations is not None:
        if not cfg.distill.experts:
            raise CliError("--distill-iterations: give --experts too")
        if args.distill_iterations < 1:
            raise CliError(f"--distill-iterations must be at least 1, got {args.distill_iterations}")
        cfg = dataclasses.replace(cfg, distill=dataclasses.replace(cfg.distill, iterations=args.distill_iterations))
    if args.eval_every:
        cfg = dataclasses.replace(cfg, eval_every=args.eval_every, checkpoint_every=args.eval_every,
                                  log_every=max(100, args.eval_every // 10))
    elif saved:
        cfg = dataclasses.replace(cfg, **{k: int(saved[k]) for k in ("eval_every", "checkpoint_every", "log_every")
                                          if k in saved})
    return cfg


def cmd_train_ll(args) -> int:
    from hvc_core.skills.tracker import SkillTrainer

    cfg = train_config(args)
    if args.ray_address and not args.serial:  # before the run folder is touched
        from hvc_core.training.system import RayClusterError, check_cluster
        try:
            check_cluster(args.ray_address)
        except RayClusterError as e:
            raise CliError(f"--ray-address: {e}") from None
    return _run_to_end(lambda: SkillTrainer(cfg, args.run, resume=args.resume, serial=args.serial,
                                            ray_address=args.ray_address, progress=not args.json),
                       "train", args.json,
                       lambda res: f"run {args.run}: env_steps {res['env_steps']}, learner_steps {res['learner_steps']}, "
                                   f"fraction_tracked {res['fraction_tracked']:.3f}, mean_reward {res['mean_reward']:.3f}, "
                                   f"{res['wall_seconds']:.0f} s")


def _run_to_end(make, method: str, as_json: bool, summary) -> int:
    """Build a trainer or refiner (its bad-input errors become one CLI error line), run it to
    its end, close it, and print its result as JSON or as the one-line summary."""
    from hvc_core.runs.checkpoint import CheckpointError
    from hvc_core.training.system import RayClusterError
    try:
        worker = make()
    except (CheckpointError, KeyError, FileNotFoundError, ValueError, RayClusterError) as e:
        raise CliError(str(e).strip('"')) from None
    try:
        res = getattr(worker, method)()
    finally:
        worker.close()
    print(json.dumps(res, indent=2) if as_json else summary(res))
    return 0


def cmd_refine_ll(args) -> int:
    import dataclasses
    from hvc_core.skills.refine import RefineConfig, SkillRefiner

    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(RefineConfig)
             if getattr(args, f.name, None) is not None}
    if args.resume and (Path(args.run) / "config.json").is_file():  # the run's own config, budget as given
        saved = json.loads((Path(args.run) / "config.json").read_text()).get("refine", {})
        given = {**saved, **given}
    return _run_to_end(lambda: SkillRefiner(args.source, args.run, RefineConfig(**given), resume=args.resume,
                                            eval_episodes=args.eval_episodes, progress=not args.json,
                                            serial=True if args.serial else None,
                                            ray_address=args.ray_address),
                       "refine", args.json,
                       lambda res: f"run {args.run}: iteration {res.get('iteration')}, "
                                   f"fraction_tracked {res['fraction_tracked']:.3f}, mean_reward {res['mean_reward']:.3f}")


def cmd_eval_ll(args) -> int:
    from hvc_core.runs.checkpoint import CheckpointError, resolve_checkpoint
    from hvc_core.skills.tracker import evaluate, load_policy, make_env
    from hvc_core.skills.zoo import ZOO_DIR, zoo_entries
    import torch
    torch.set_num_threads(1)  # one small forward pass per step: more threads only contend for the cores

    if args.zoo:
        targets = [(name, path) for name, path in zoo_entries()]
        if not targets:
            raise CliError(f"{ZOO_DIR}: no shipped skills")
    elif args.target:
        targets = [(None, args.target)]
    else:
        raise CliError("give a run folder or checkpoint, or --zoo")
    rows = []
    for name, target in targets:
        try:
            path = resolve_checkpoint(target)
            policy, cfg = load_policy(path)
        except CheckpointError as e:
            raise CliError(str(e)) from None
        if args.transitions:
            if cfg["controller"] != "switching":
                raise CliError(f"--transitions: {path} is a {cfg['controller']!r} skill; only a switching "
                               "controller runs on a transition graph")
            from hvc_core.skills.controllers import behaviour_mismatch
            try:
                why = behaviour_mismatch(args.transitions, cfg.get("transitions", ""))
            except (FileNotFoundError, ValueError) as e:
                raise CliError(str(e)) from None
            if why:
                raise CliError(f"--transitions {args.transitions}: {why} of {path}; the policy's 1-of-k input "
                               "would mean other behaviours")
            cfg = {**cfg, "transitions": args.transitions}
        env = make_env(cfg, {"held-out": "eval", "all": "all"}[args.starts], seed=args.seed)
        if args.search_iterations and args.sampled:
            raise CliError("--sampled: the search picks one action per step; drive with the policy's own "
                           "Gaussian without --search-iterations")
        if args.search_iterations:
            from hvc_core.skills.refine import OneStepSearch, RefineConfig, SearchDriver
            policy = SearchDriver(OneStepSearch(env, policy, RefineConfig(search_iterations=args.search_iterations,
                                                                          objective=args.search_objective,
                                                                          horizon=args.search_horizon)))
        torch.manual_seed(args.seed)  # the sampled actions of --sampled
        res = evaluate(policy, env, args.episodes, deterministic=not args.sampled)
        rows.append({"skill": name or cfg.get("clip") or cfg["controller"], "clip": cfg.get("clip", ""),
                     "controller": cfg["controller"], "checkpoint": str(path),
                     "actions": "sampled" if args.sampled else "mean", **res})
    if args.json:
        print(json.dumps(rows if args.zoo else rows[0], indent=2))
    else:
        _print_table([{k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()} for r in rows],
                     ["skill", "controller", "clip", "episodes", "fraction_tracked", "mean_reward", "episode_length"])
    return 0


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

    tll = sub.add_parser("train-ll", help="train a low-level skill (tracking policy or controller)")
    tll.add_argument("--clip", help="clip id to track (controller 'clip')")
    tll.add_argument("--controller", default="clip", help="clip | steerable | switching")
    tll.add_argument("--run", required=True, help="run folder, e.g. runs/run-09_04")
    tll.add_argument("--steps", type=int, help="environment steps to train for, in total (default: "
                     f"{DEFAULT_TRAIN_STEPS:,}; with --resume, the run's own)")
    tll.add_argument("--actors", type=int, help="Ray actors (default 1; with --resume, the run's own)")
    tll.add_argument("--ray-address", help="join an existing Ray cluster instead of starting a local one")
    tll.add_argument("--serial", action="store_true", help="run actor and learner in this process (no Ray)")
    tll.add_argument("--resume", action="store_true", help="continue from the run's latest checkpoint")
    tll.add_argument("--init-from", help="start a new run from this policy checkpoint (e.g. a shipped skill) "
                                         "instead of pre-training (with --resume: the same flags as at its "
                                         "start); counters carry on, its critic too where the file has one, "
                                         f"else a fresh one (--critic-warmup defaults to {INIT_FROM_CRITIC_WARMUP})")
    tll.add_argument("--library", dest="clip_library", help="clip library (default: the shipped one)")
    tll.add_argument("--transitions", help="transition-graph file (controller 'switching')")
    tll.add_argument("--eval-every", type=int, help="env steps between evaluations and checkpoints")
    tll.add_argument("--eta", type=float, help="KL weight η of eq. 3 (default: the config's)")
    tll.add_argument("--lr-actor", type=float, help="actor learning rate (default: the config's, 1e-4)")
    tll.add_argument("--critic-warmup", type=int, help="learner updates that train only the critic before the "
                                                        "actor moves (for a pre-trained or distilled actor)")
    tll.add_argument("--experts", help="switching: initialise by DAgger from these single-clip skills "
                                       "('zoo' or a folder of <behaviour>.pt)")
    tll.add_argument("--distill-iterations", type=int, help="DAgger iterations with --experts (default 6: "
                     "the experts drive the first, the student the rest)")
    tll.add_argument("--seed", type=int, default=0)
    tll.add_argument("--json", action="store_true")
    tll.set_defaults(func=cmd_train_ll)
    rll = sub.add_parser("refine-ll", help="refine a skill by DAgger from a one-step search over its actions "
                                          "(a stage after RL, not the paper's method)")
    rll.add_argument("source", help="skill checkpoint or run folder to refine (e.g. hvc_core/data/skills/run.pt); "
                                    "with --resume, the run's own")
    rll.add_argument("--run", required=True, help="run folder for the refined skill, e.g. runs/refine-run")
    rll.add_argument("--iterations", type=int, help="DAgger iterations in total (default 12)")
    rll.add_argument("--steps-per-iteration", type=int, help="env steps driven and labelled per iteration (default 800)")
    rll.add_argument("--search-iterations", type=int, help="L-BFGS-B iterations per labelled state (default 5)")
    rll.add_argument("--objective", choices=SEARCH_OBJECTIVES,
                     help="what the search maximises: the next step's tracking reward (default); that reward "
                          "with the walker turned onto the reference heading (no labels for unobservable heading "
                          "drift); or turned by its heading offset before the step (only the step's own drift counts)")
    rll.add_argument("--horizon", type=int, help="control steps each candidate action is scored over, the policy "
                     "driving after it (default 1: the next step only)")
    rll.add_argument("--updates-per-iteration", type=int, help="regression minibatches per iteration (default 600)")
    rll.add_argument("--batch-size", type=int, help="regression minibatch size (default 128)")
    rll.add_argument("--lr", type=float, help="Adam step size of the regression (default 1e-4)")
    rll.add_argument("--driver-noise", type=float, help="noise on the policy's mean action while it drives (default 0.02)")
    rll.add_argument("--anchor-weight", type=float,
                     help="weight of the anchor term (default 0: none): the regression also fits the anchor "
                          "policy's mean action on states reached driving with the RL noise σ, keeping its "
                          "recovery from perturbations")
    rll.add_argument("--anchor", help="the anchor policy's checkpoint (default: the source skill), e.g. the "
                                      "skill's RL policy when refining a refined one")
    rll.add_argument("--anchor-steps", type=int, help="perturbed states added to the anchor's per iteration (default 800)")
    rll.add_argument("--labels-from", help="a refine run (or checkpoint) of the same skill, objective and horizon "
                                           "whose search labels start this run's aggregate")
    rll.add_argument("--actors", type=int, help="labellers sharing each iteration's driving and labelling "
                     "(default 1, in process; more run as Ray actors)")
    rll.add_argument("--ray-address", help="join an existing Ray cluster instead of starting a local one")
    rll.add_argument("--serial", action="store_true", help="run every labeller in this process (tests, debugging)")
    rll.add_argument("--seed", type=int)
    rll.add_argument("--eval-episodes", type=int, default=10, help="held-out episodes evaluated per iteration")
    rll.add_argument("--resume", action="store_true", help="continue after the run's last complete iteration "
                     "(the budget, the fit, --updates-per-iteration, --batch-size, --lr, and --actors may change)")
    rll.add_argument("--json", action="store_true")
    rll.set_defaults(func=cmd_refine_ll)
    ell = sub.add_parser("eval-ll", help="evaluate a skill on held-out start times")
    ell.add_argument("target", nargs="?", help="run folder or checkpoint file")
    ell.add_argument("--zoo", action="store_true", help="evaluate every shipped skill")
    ell.add_argument("--episodes", type=int, default=10)
    ell.add_argument("--transitions", help="switching controllers: evaluate on this transition-graph file "
                     "(same behaviours) instead of the run's own, e.g. the shipped one after training on another")
    ell.add_argument("--search-iterations", type=int, default=0,
                     help="drive with the one-step action search of refine-ll in the loop, this many L-BFGS-B "
                          "iterations per step (slow: the score of refine-ll's expert, not of the policy alone)")
    ell.add_argument("--starts", choices=["held-out", "all"], default="held-out",
                     help="start times to evaluate from: the held-out ones (default, where the targets are "
                          "measured) or every one, training starts included; with --episodes equal to their "
                          "number, each once (more episodes go round them again)")
    ell.add_argument("--search-horizon", type=int, default=1, help="steps each candidate is scored over (refine-ll's --horizon)")
    ell.add_argument("--search-objective", choices=SEARCH_OBJECTIVES, default="reward",
                     help="what that search maximises (refine-ll's --objective)")
    ell.add_argument("--sampled", action="store_true",
                     help="drive with actions sampled from the policy's own Gaussian (its fixed σ, 0.1) instead "
                          "of its mean action: how well the skill recovers from the perturbations RL trained it "
                          "under (seeded by --seed)")
    ell.add_argument("--seed", type=int, default=0)
    ell.add_argument("--json", action="store_true")
    ell.set_defaults(func=cmd_eval_ll)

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
