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


def print_result(res: dict, as_json: bool, width: int = 34, digits: int | None = 3) -> None:
    """A command's result: indented JSON with --json, else one `key value` line per field
    (floats to `digits` places; None prints them as they are)."""
    if as_json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:<{width}} {v:.{digits}f}" if isinstance(v, float) and digits is not None
                  else f"{k:<{width}} {v}")


# --- bench ---------------------------------------------------------------------------------
def cmd_bench_env(args) -> int:
    from hvc_core.bench.env_bench import bench_env
    print_result(bench_env(steps=args.steps, vision_steps=args.vision_steps, seed=args.seed), args.json)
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
        from hvc_core.skills.build import load_policy, make_env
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
    print_result(bench_refine(skill=args.skill, states=args.states, search_iterations=args.search_iterations,
                              objective=args.objective, horizon=args.horizon), args.json)
    return 0


def cmd_bench_train(args) -> int:
    from hvc_core.bench.train_bench import bench_train
    print_result(bench_train(ray_seconds=args.ray_seconds), args.json)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hvc", description="Hierarchical visuomotor control of simulated humanoids.")
    sub = p.add_subparsers(dest="command", required=True)

    from hvc_core.cli_mocap import add_parsers as add_mocap_parsers
    add_mocap_parsers(sub)
    from hvc_core.cli_skills import add_parsers as add_skill_parsers
    add_skill_parsers(sub)
    from hvc_core.cli_zoo import add_parsers as add_zoo_parsers
    add_zoo_parsers(sub)
    app = sub.add_parser("app", help="start the Streamlit dashboard (bound to 127.0.0.1 unless asked)")
    app.add_argument("--port", type=int, default=8501)
    app.add_argument("--runs", default="runs", help="runs folder to show (default: runs)")
    app.add_argument("--address", default="127.0.0.1", help="bind address (default 127.0.0.1; 0.0.0.0 exposes it)")
    app.set_defaults(func=cmd_app)

    demo = sub.add_parser("demo", help="main job on the shipped defaults: skills, fragments, agents, recorded episodes, analyses, report")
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
    add_task_parsers(sub, bsub)
    from hvc_core.cli_highlevel import add_bench_parser, add_parsers as add_highlevel_parsers
    add_highlevel_parsers(sub)
    add_bench_parser(bsub)
    from hvc_core.cli_analyses import add_parsers as add_analyse_parsers
    add_analyse_parsers(sub)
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
