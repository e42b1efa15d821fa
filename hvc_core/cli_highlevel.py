"""The `hvc train-hl` and `hvc eval-hl` commands (kept beside cli.py, which wires them in)."""
from __future__ import annotations

import json
from pathlib import Path

from hvc_core.cli import CliError, print_result


def _channels(text: str | None) -> tuple[int, ...] | None:
    """`--encoder-channels 8,16,16` → (8, 16, 16): one ResNet section per number."""
    if text is None:
        return None
    try:
        ch = tuple(int(x) for x in text.split(","))
    except ValueError:
        ch = ()
    if not ch or min(ch) < 1:
        raise CliError(f"--encoder-channels {text}: expected positive integers separated by commas, e.g. 8,16,16")
    return ch


def cmd_train_hl(args) -> int:
    from hvc_core.highlevel.config import HL_CONTROLLERS, PRESETS, preset_config
    from hvc_core.highlevel.trainer import HLTrainer
    from hvc_core.runs.checkpoint import CheckpointError
    from hvc_core.tasks import TASK_NAMES
    if args.task not in TASK_NAMES:
        raise CliError(f"--task {args.task}: unknown task (valid: {', '.join(TASK_NAMES)})")
    if args.controller not in HL_CONTROLLERS:
        raise CliError(f"--controller {args.controller}: unknown controller (valid: {', '.join(HL_CONTROLLERS)})")
    if args.preset and args.preset not in PRESETS:
        raise CliError(f"--preset {args.preset}: no such preset (valid: {', '.join(PRESETS)})")
    if args.fragments and args.controller not in ("fragments", "query"):
        raise CliError(f"--fragments is for --controller fragments or query, not {args.controller}")
    if args.fragments and not Path(args.fragments).is_file():
        raise CliError(f"--fragments {args.fragments}: no such fragment library")
    if args.init_from and args.resume:
        raise CliError("--init-from starts a new run; --resume continues one: give one of them")
    over = dict(steps=args.steps, actors=args.actors, seed=args.seed, fragments=args.fragments,
                init_from=args.init_from, critic_warmup=args.critic_warmup, log_every=args.log_every,
                checkpoint_every=args.checkpoint_every, lr=args.lr, batch_size=args.batch_size, start=args.start,
                encoder_channels=_channels(args.encoder_channels), updates_per_trajectory=args.updates_per_trajectory)
    if args.updates_per_trajectory is not None and not args.updates_per_trajectory > 0:
        raise CliError(f"--updates-per-trajectory must be positive, got {args.updates_per_trajectory}")
    if args.lr is not None and not args.lr > 0:
        raise CliError(f"--lr must be positive, got {args.lr}")
    cfg = preset_config(args.task, args.controller, args.preset, **over)
    if args.ray_address and not args.serial:
        from hvc_core.training.system import RayClusterError, check_cluster
        try:
            check_cluster(args.ray_address)
        except RayClusterError as e:
            raise CliError(f"--ray-address: {e}") from None
    try:
        trainer = HLTrainer(cfg, args.run, resume=args.resume, serial=args.serial, ray_address=args.ray_address,
                            progress=not args.json)
    except (CheckpointError, ValueError, FileNotFoundError, KeyError) as e:
        raise CliError(str(e).strip("'\"")) from None
    try:
        res = trainer.train()
    finally:
        trainer.close()
    print(json.dumps(res, indent=2) if args.json else
          f"run {args.run}: env_steps {res['env_steps']}, learner_steps {res['learner_steps']}, "
          f"{res['episodes']} episodes, {res['wall_seconds']:.0f} s")
    return 0


def cmd_eval_hl(args) -> int:
    from hvc_core.highlevel.evaluate import AGENTS_DIR, evaluate, evaluate_zoo
    from hvc_core.runs.checkpoint import CheckpointError
    if args.episodes < 1:
        raise CliError(f"--episodes must be at least 1, got {args.episodes}")
    if bool(args.zoo) == bool(args.target):
        raise CliError("give a run folder or checkpoint, or --zoo (the shipped agents), not both")
    if args.only and not args.zoo:
        raise CliError("--only names shipped agents: it goes with --zoo")
    try:
        if args.zoo:
            if not list(AGENTS_DIR.glob("*.pt")):
                raise CliError(f"no shipped agents in {AGENTS_DIR}")
            only = [a for a in (args.only or "").split(",") if a]
            out = evaluate_zoo(episodes=args.episodes, seed=args.seed, progress=not args.json, only=only)
        else:
            out = evaluate(args.target, episodes=args.episodes, seed=args.seed, record=args.record,
                           progress=not args.json, out_dir=args.out)
    except (CheckpointError, ValueError, FileNotFoundError, KeyError) as e:
        raise CliError(str(e).strip("'\"")) from None
    print_result(out, args.json, width=24, digits=None)
    return 0


def add_parsers(sub) -> None:
    from hvc_core.highlevel.config import HL_CONTROLLERS
    from hvc_core.tasks.starts import START_KINDS
    t = sub.add_parser("train-hl", help="train a high-level agent (LSTM over vision and proprioception) on a task")
    t.add_argument("--task", required=True, help="go_to_target | walls | gaps | forage | heterogeneous_forage")
    t.add_argument("--controller", required=True, help=" | ".join(HL_CONTROLLERS))
    t.add_argument("--run", required=True, help="run folder (runs/<name>)")
    t.add_argument("--fragments", default=None, help="fragment library (fragments/query; default the shipped one)")
    t.add_argument("--preset", default=None, help="Table 1 preset (default: the task's own)")
    t.add_argument("--steps", type=int, default=None, help="env (control) steps to train for")
    t.add_argument("--actors", type=int, default=None)
    t.add_argument("--ray-address", default=None)
    t.add_argument("--serial", action="store_true", help="actors in this process (no Ray)")
    t.add_argument("--resume", action="store_true")
    t.add_argument("--init-from", default=None, help="a high-level checkpoint or run whose agent starts this run")
    t.add_argument("--critic-warmup", type=int, default=None, help="learner updates that train only the critic")
    t.add_argument("--log-every", type=int, default=None)
    t.add_argument("--checkpoint-every", type=int, default=None)
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--lr", type=float, default=None, help="Adam learning rate (default 1e-4)")
    t.add_argument("--batch-size", type=int, default=None, help="unrolls per learner update (default 16)")
    t.add_argument("--encoder-channels", default=None,
                   help="ResNet sections of the image encoder, e.g. 8,16,16 (default 16,32,32, the paper's)")
    t.add_argument("--updates-per-trajectory", type=float, default=None,
                   help="learner updates per unroll written (default 0.25: each step is replayed ~4 times)")
    t.add_argument("--start", choices=START_KINDS, default=None,
                   help="episode start states: reference (default: the core clips), controller (the "
                        "low-level controller's own reference, entered in phase) or upright")
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=cmd_train_hl)
    e = sub.add_parser("eval-hl", help="evaluate a high-level agent; --record writes every episode (HDF5)")
    e.add_argument("target", nargs="?", default=None, help="run folder or checkpoint")
    e.add_argument("--zoo", action="store_true", help="every shipped agent (hvc_core/data/agents), beside its random floor")
    e.add_argument("--only", default=None, help="with --zoo: these agents only (names, comma-separated, "
                   "e.g. walls-fragments)")
    e.add_argument("--episodes", type=int, default=50)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--record", action="store_true", help="write <run>/episodes/episode_<seed>.h5")
    e.add_argument("--out", default=None, help="folder whose episodes/ gets the records (default: the run's)")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_eval_hl)
    sw = sub.add_parser("sweep", help="a grid of train-hl runs x seeds from a spec file, in parallel on Ray; resumable")
    sw.add_argument("spec", help="sweep spec (YAML), e.g. analyses/sweeps/fragment_length.yaml")
    sw.add_argument("--out", default=None, help="sweep folder (default runs/sweeps/<name>)")
    sw.add_argument("--actors", type=int, default=None, help="runs at once (default: the Ray CPUs)")
    sw.add_argument("--ray-address", default=None)
    sw.add_argument("--serial", action="store_true", help="one run after another in this process")
    sw.add_argument("--seeds", default=None, help="comma-separated subset of the spec's seeds, e.g. 0")
    sw.add_argument("--steps", type=int, default=None, help="env steps per run instead of the spec's")
    sw.add_argument("--share-from", default=None, help="another sweep folder (run or shipped) whose finished runs "
                    "of exactly the same config are taken over instead of trained again (e.g. "
                    "hvc_core/data/sweeps/fragment_length for fragment_count's dup1)")
    sw.add_argument("--only", default=None, help="comma-separated subset of the grid's labels, e.g. dup2,dup4 "
                                                 "(the index still lists every run)")
    sw.add_argument("--ship", default=None, help="afterwards copy index, configs and metric logs here "
                    "(e.g. hvc_core/data/sweeps/<name>)")
    sw.add_argument("--json", action="store_true")
    sw.set_defaults(func=cmd_sweep)
    rp = sub.add_parser("report", help="one self-contained HTML report (and PDF) of run and sweep folders")
    rp.add_argument("folders", nargs="+", help="high-level or skill run folders, sweep folders")
    rp.add_argument("--out", required=True, help="report.html")
    rp.add_argument("--pdf", default=None, help="also print it to this PDF (headless Chromium)")
    rp.add_argument("--title", default="hvc report")
    rp.add_argument("--json", action="store_true")
    rp.set_defaults(func=cmd_report)
    zoo = sub.choices.get("zoo")
    if zoo is not None:  # `hvc zoo export-hl` beside `hvc zoo export`
        zsub = next(a for a in zoo._actions if a.__class__.__name__ == "_SubParsersAction")
        z = zsub.add_parser("export-hl", help="copy a high-level run's latest agent (no replay) into hvc_core/data/agents")
        z.add_argument("run", help="high-level run folder or checkpoint")
        z.add_argument("--name", required=True, help="<task>-<controller>, e.g. go_to_target-fragments")
        z.set_defaults(func=cmd_zoo_export_hl)


def cmd_bench_hl(args) -> int:
    from hvc_core.bench.hl_bench import bench_hl
    out = bench_hl(seconds=args.seconds, warmup=args.warmup)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in out["rows"]:
            print(f"{r['task']:<14} {r['controller']:<10} actors {r['actor_env_steps_per_s']:7.1f} env/s  learner "
                  f"{r['learner_transitions_per_s']:7.1f} tr/s  ratio {r['learner_over_actor']:.2f}  "
                  f"2/1 actors {r['scaling_2_over_1']:.2f}")
    return 0


def cmd_zoo_export_hl(args) -> int:
    from hvc_core.highlevel.evaluate import AGENTS_DIR
    from hvc_core.highlevel.trainer import export_agent
    from hvc_core.runs.checkpoint import CheckpointError
    try:
        out = export_agent(args.run, AGENTS_DIR / f"{args.name}.pt")
    except (CheckpointError, FileNotFoundError) as e:
        raise CliError(str(e)) from None
    print(out)
    return 0


def cmd_sweep(args) -> int:
    from analyses.sweep import SweepError, load_spec, ship_sweep, sweep
    try:
        seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else None
    except ValueError:
        raise CliError(f"--seeds {args.seeds!r}: expected comma-separated integers, e.g. 0,1") from None
    try:
        only = [x for x in args.only.split(",") if x] if args.only else None
        index = sweep(args.spec, out=args.out, parallel=args.actors, ray_address=args.ray_address,
                      serial=args.serial, progress=not args.json, seeds=seeds, steps=args.steps, only=only,
                      share_from=args.share_from)
    except SweepError as e:
        raise CliError(str(e)) from None
    if args.ship:
        root = Path(args.out) if args.out else Path("runs") / "sweeps" / load_spec(args.spec)["name"]
        try:
            ship_sweep(root, args.ship)
        except SweepError as e:
            raise CliError(str(e)) from None
    if args.json:
        print(json.dumps(index, indent=2))
    else:
        for r in index["runs"]:
            print(f"{r['name']:<28} {r['status']}")
    failed = [r for r in index["runs"] if r["status"] == "failed"]
    return 1 if failed else 0


def cmd_report(args) -> int:
    from analyses.report import build_report
    for f in args.folders:
        if not Path(f).is_dir():
            raise CliError(f"{f}: no such folder")
    try:
        res = build_report(args.folders, args.out, pdf=args.pdf, title=args.title)
    except ValueError as e:
        raise CliError(str(e)) from None
    print(json.dumps(res, indent=2) if args.json else f"report: {res['html']}" +
          (f"  pdf: {res['pdf']}" if "pdf" in res else ""))
    return 0


def add_bench_parser(bsub) -> None:
    b = bsub.add_parser("hl", help="high-level actors' env steps/s against the learner's transitions/s (1 and 2 Ray actors)")
    b.add_argument("--seconds", type=float, default=30.0, help="measured wall time per configuration")
    b.add_argument("--warmup", type=float, default=10.0)
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench_hl)
