"""The `hvc tasks …` and `hvc bench tasks` commands (kept beside cli.py, which wires them in)."""
from __future__ import annotations

import json
from pathlib import Path

from hvc_core.cli import CliError, print_result


def _check_names(args) -> None:
    from hvc_core.highlevel.controllers import CONTROLLERS
    from hvc_core.tasks import TASK_NAMES
    if args.task not in TASK_NAMES:
        raise CliError(f"--task {args.task}: unknown task (valid: {', '.join(TASK_NAMES)})")
    if args.controller not in CONTROLLERS:
        raise CliError(f"--controller {args.controller}: unknown controller (valid: {', '.join(CONTROLLERS)})")
    if args.fragments and args.controller != "fragments":
        raise CliError(f"--fragments is for --controller fragments, not {args.controller}")
    if args.fragments and not Path(args.fragments).is_file():
        raise CliError(f"--fragments {args.fragments}: no such fragment library")
    if args.video and Path(args.video).suffix.lower() != ".mp4":
        raise CliError(f"--video {args.video}: expected an .mp4 path")


def task_rows() -> list[dict]:
    from hvc_core.highlevel.controllers import CONTROLLERS
    from hvc_core.tasks import TASK_NAMES, make_task
    rows = []
    for name in TASK_NAMES:
        t = make_task(name)
        rows.append({"task": name, "vision": t.vision, "time_limit_s": t.time_limit, "measure": t.measure_name,
                     "bodies": ["humanoid", "ball"], "controllers": list(CONTROLLERS)})
    return rows


def cmd_tasks_list(args) -> int:
    rows = task_rows()
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    for r in rows:
        print(f"{r['task']:<22} vision {'yes' if r['vision'] else 'no ':<4} {r['time_limit_s']:>4.0f} s  "
              f"measure {r['measure']:<24} controllers {', '.join(r['controllers'])}")
    return 0


def cmd_tasks_play(args) -> int:
    from hvc_core.highlevel.controllers import ActionError
    from hvc_core.highlevel.play import play
    _check_names(args)
    try:
        out = play(args.task, args.controller, episodes=args.episodes, seed=args.seed, fragments=args.fragments,
                   video=args.video, progress=not args.json, start=args.start)
    except (ValueError, KeyError, FileNotFoundError, ActionError) as e:
        raise CliError(str(e).strip("'\"")) from None
    print_result(out, args.json, width=24, digits=None)
    return 0


def cmd_tasks_floors(args) -> int:
    """Every task × controller with a random high level: the table of random floors."""
    from hvc_core.highlevel.controllers import CONTROLLERS
    from hvc_core.highlevel.play import play
    from hvc_core.io import write_json_atomic
    from hvc_core.tasks import TASK_NAMES
    if args.episodes < 1:
        raise CliError(f"--episodes must be at least 1, got {args.episodes}")
    rows = [play(t, c, episodes=args.episodes, seed=args.seed, progress=not args.json, start=args.start)
            for t in TASK_NAMES for c in CONTROLLERS]
    out = {"policy": "random", "start": args.start, "episodes": args.episodes, "seed": args.seed, "rows": rows}
    if args.out:
        write_json_atomic(args.out, out)
    print(json.dumps(out, indent=2) if args.json else "\n".join(
        f"{r['task']:<22} {r['controller']:<11} {r['mean_return']:8.2f}  [{r['return_ci95'][0]:.2f}, "
        f"{r['return_ci95'][1]:.2f}]" for r in rows))
    return 0


def cmd_bench_tasks(args) -> int:
    from hvc_core.bench.tasks_bench import bench_tasks
    out = bench_tasks(steps=args.steps, vision_steps=args.vision_steps, tasks=args.tasks)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in out["rows"]:
            print(f"{r['task']:<22} {r['controller']:<10} hvc {r['hvc_steps_per_s']:8.1f}/s  "
                  f"dm_control {r['dmc_steps_per_s']:7.1f}/s  ratio {r['ratio_vs_dmc']:.1f}")
    return 0


def add_parsers(sub, bsub) -> None:
    """`hvc tasks list|play` under `sub`, `hvc bench tasks` under `bsub`."""
    from hvc_core.highlevel.controllers import CONTROLLERS
    from hvc_core.tasks.starts import START_KINDS
    tasks = sub.add_parser("tasks", help="the paper's five tasks: list them, watch a random high level play them")
    tsub = tasks.add_subparsers(dest="tasks_command", required=True)
    tl = tsub.add_parser("list", help="the tasks, their vision, time limit, measure and controllers")
    tl.add_argument("--json", action="store_true")
    tl.set_defaults(func=cmd_tasks_list)
    tp = tsub.add_parser("play", help="episodes of a uniform-random high level (the floor for trained agents)")
    tp.add_argument("--task", required=True, help="go_to_target | walls | gaps | forage | heterogeneous_forage")
    tp.add_argument("--controller", required=True, help=" | ".join(CONTROLLERS))
    tp.add_argument("--fragments", default=None, help="fragment library (default hvc_core/data/fragments.json)")
    tp.add_argument("--policy", choices=("random",), default="random", help="the high level (random)")
    tp.add_argument("--episodes", type=int, default=10)
    tp.add_argument("--seed", type=int, default=0)
    tp.add_argument("--video", default=None, help="mp4 of the first episodes (up to 300 steps): third-person | egocentric")
    tp.add_argument("--start", choices=START_KINDS, default="reference",
                    help="start states: reference (the core clips), controller (the controller's own, in phase), upright")
    tp.add_argument("--json", action="store_true")
    tp.set_defaults(func=cmd_tasks_play)
    tf = tsub.add_parser("floors", help="random floors of every task x controller (hvc tasks play for each)")
    tf.add_argument("--episodes", type=int, default=50)
    tf.add_argument("--seed", type=int, default=0)
    tf.add_argument("--start", choices=START_KINDS, default="reference", help="start states (as tasks play)")
    tf.add_argument("--out", default=None, help="write the table as JSON (e.g. hvc_core/data/floors.json)")
    tf.add_argument("--json", action="store_true")
    tf.set_defaults(func=cmd_tasks_floors)
    bt = bsub.add_parser("tasks", help="control steps/s of every task on hvc vs dm_control, same policy, resets included")
    bt.add_argument("--steps", type=int, default=600, help="control steps per proprioceptive row")
    bt.add_argument("--vision-steps", type=int, default=150, help="control steps per vision row (dm_control side)")
    bt.add_argument("--tasks", nargs="*", default=None, help="a subset of the tasks")
    bt.add_argument("--json", action="store_true")
    bt.set_defaults(func=cmd_bench_tasks)
