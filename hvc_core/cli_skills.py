"""The low-level skill commands: `hvc train-ll`, `refine-ll` and `eval-ll` (kept beside cli.py,
which wires them in; what is built from the skills is in cli_zoo.py)."""
from __future__ import annotations

import json
from pathlib import Path

from hvc_core.cli import SEARCH_OBJECTIVES, CliError, _print_table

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

    from hvc_core.skills.build import CONTROLLERS, SkillConfig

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
    if args.handover_from or args.handover_fraction is not None:
        from hvc_core.skills.handover import check_handover
        if args.controller != "clip":
            raise CliError("--handover-from: only single-clip skills take handover starts")
        if not args.handover_from:
            raise CliError("--handover-fraction: give --handover-from too")
        h = dataclasses.replace(cfg.handover, skills=tuple(x for x in args.handover_from.split(",") if x))
        if args.handover_fraction is not None:
            h = dataclasses.replace(h, fraction=args.handover_fraction)
        try:
            check_handover(h)
        except (ValueError, FileNotFoundError) as e:
            raise CliError(f"--handover-from/--handover-fraction: {str(e).strip(chr(34))}") from None
        cfg = dataclasses.replace(cfg, handover=h)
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
    from hvc_core.skills.build import load_policy, make_env
    from hvc_core.skills.evaluation import evaluate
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
            from hvc_core.skills.labelling import OneStepSearch, SearchDriver
            from hvc_core.skills.refine import RefineConfig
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


def add_parsers(sub) -> None:
    """The skill commands under the top-level subparsers `sub`."""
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
    tll.add_argument("--handover-from", help="comma-separated zoo skills (e.g. stand,left_turn,right_turn) whose "
                     "states start a share of the training episodes, as a cold switch into this clip would "
                     "(not the paper's method; docs/skills.md)")
    tll.add_argument("--handover-fraction", type=float, help="share of training episodes started so (default 0.5)")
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
