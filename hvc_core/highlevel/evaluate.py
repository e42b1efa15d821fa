"""`hvc eval-hl`: a trained high-level agent on fresh episodes, optionally recorded.

Episode i uses seed `seed * 1_000_003 + i` for its layout and start state, so an episode is
named by its seed and re-simulates from it (`resimulate`). The summary is the row of the
agents' table: return with its bootstrap CI, length, the task's measure, and the number of
distinct fragments (or behaviours) ever selected over the episodes ("45/105")."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hvc_core.highlevel.actor import build_agent, build_env
from hvc_core.highlevel.agent import Policy, agent_proprio
from hvc_core.highlevel.play import bootstrap_ci, episode_seed, repo_relative
from hvc_core.highlevel.trainer import hl_config_of
from hvc_core.io import file_sha256
from hvc_core.runs.checkpoint import load_checkpoint, resolve_checkpoint
from hvc_core.runs.records import write_record


AGENTS_DIR = Path(__file__).resolve().parents[1] / "data" / "agents"


def evaluate_zoo(episodes: int = 50, seed: int = 0, progress: bool = True, only: list[str] | None = None) -> dict:
    """Every shipped agent (or those named in `only`) on `episodes` episodes, beside the
    random floor of its task, controller, start states and fragment library (the query
    head's floor is the random fragments policy over its library), with the env steps and
    wall time it was trained for."""
    from hvc_core.highlevel.play import play
    from hvc_core.runs.checkpoint import read_counters
    from hvc_core.tasks import make_task
    paths = sorted(AGENTS_DIR.glob("*.pt"))
    if only:
        unknown = sorted(set(only) - {p.stem for p in paths})
        if unknown:
            raise ValueError(f"no shipped agent {', '.join(unknown)} (shipped: {', '.join(p.stem for p in paths)})")
        paths = [p for p in paths if p.stem in only]
    rows = []
    for path in paths:
        row = evaluate(path, episodes=episodes, seed=seed, progress=progress)
        counters = read_counters(load_checkpoint(path)["counters"])
        floor = play(row["task"], "fragments" if row["controller"] == "query" else row["controller"],
                     episodes=episodes, seed=seed, progress=False, start=row["start"], fragments=row.get("fragments"))
        row.update(agent=path.stem, env_steps=counters["env_steps"], learner_steps=counters.get("learner_steps", 0),
                   wall_seconds=counters.get("wall_seconds", 0.0), floor_mean_return=floor["mean_return"],
                   floor_return_ci95=floor["return_ci95"], floor_measure=floor[make_task(row["task"]).measure_name],
                   ci_above_floor=row["return_ci95"][0] > floor["return_ci95"][1])
        rows.append(row)
    return {"rows": rows, "episodes": episodes, "seed": seed}


def load_agent(target: str | Path):
    """(agent, config, checkpoint path, env, decision env) of a high-level run or checkpoint."""
    path = resolve_checkpoint(target)
    data = load_checkpoint(path)
    cfg = hl_config_of(data, path)
    env, dec = build_env(cfg, cfg.seed)
    if cfg.fragments_sha256 and cfg.controller in ("fragments", "query"):
        have = file_sha256(dec.path)
        if have != cfg.fragments_sha256:
            from hvc_core.runs.checkpoint import CheckpointError
            raise CheckpointError(f"{path}: trained on fragment library sha256 {cfg.fragments_sha256[:12]}…, "
                                  f"but {dec.path} is {have[:12]}… (another library)")
    agent = build_agent(cfg, env, dec, cfg.seed)
    agent.load_state_dict(data["learner"]["agent"])
    agent.requires_grad_(False)
    return agent, cfg, path, env, dec


def _body_positions(env) -> np.ndarray:
    sim = env.sim
    ids = np.array(sorted(sim.humanoid.body_ids.values())) if hasattr(sim, "humanoid") else np.array([sim.root_body])
    return env.data.xpos[ids].astype(np.float32)


def run_episode(agent, cfg, env, dec, seed: int, record: bool = False, policy_seed: int = 0) -> tuple[dict, dict | None]:
    """One episode; returns its stats and (with `record`) the record's contents."""
    pol = Policy(agent, seed=policy_seed)
    obs = dec.reset(seed)
    d0 = env.data
    initial = {"qpos": d0.qpos.copy(), "qvel": d0.qvel.copy(), "act": d0.act.copy(), "ctrl": d0.ctrl.copy()}
    steps: dict[str, list] = {}
    decisions: dict[str, list] = {}
    ret, n, chosen, act, queue, need = 0.0, 0, [], None, [], True
    terminated = truncated = False

    def add(table, **kw):
        for k, v in kw.items():
            table.setdefault(k, []).append(np.asarray(v))

    def snapshot() -> dict:
        cam = env.camera()
        return dict(qpos=env.data.qpos.copy(), qvel=env.data.qvel.copy(), body_pos=_body_positions(env),
                    camera_pos=cam["position"], camera_rot=cam["rotation"])

    dec.snapshot = snapshot if record else None
    while True:
        prev_r, prev_a, proprio = pol.prev_reward, pol.prev_action.copy(), agent_proprio(obs)
        h, c = pol.observe(obs)
        new = need
        if new:
            mask = dec.action_mask() if dec.discrete else None
            act = pol.act(mask)
            before = snapshot() if record else None  # the state this decision's first observation shows
            d = dec.step(act["action"])
            # the state each control step of the decision starts from: before it, then after each step
            states = [before] + d.snapshots[:-1] if record else [None] * d.steps
            queue = list(zip(d.observations, d.rewards, d.decision_next, d.low_level_actions, states))
            chosen.append(act["action"])
            if record:
                keys = [k for k in ("probs", "mean", "sigma", "q", "query", "candidates", "candidate_q", "selected_key")
                        if k in act]
                add(decisions, step=n, value=act["value"], entropy=act["entropy"], log_prob=act["log_prob"],
                    **{k: act[k] for k in keys})
        nxt, r, flag, low, state = queue.pop(0)
        if record:
            add(steps, decision=new, action=act["action"], proprio=proprio, prev_reward=prev_r, prev_action=prev_a,
                h=h[0, 0].numpy(), c=c[0, 0].numpy(), **state)
            if env.vision:
                add(steps, frame=obs["egocentric"])
            if "depth" in obs:
                add(steps, depth=np.clip(obs["depth"] * 1000.0, 0, 65535).astype(np.uint16))
        if record:
            add(steps, reward=r, low_level_action=low)
        pol.record(r, act["prev_action"] if new else None)
        ret += r
        n += 1
        need = flag
        if not queue and (d.terminated or d.truncated):
            terminated, truncated = d.terminated, d.truncated
            break
        obs = nxt
    dec.snapshot = None
    stats = {"return": ret, "length": n, "measure": env.measure(), "decisions": len(chosen),
             "chosen": [int(a) for a in chosen] if dec.discrete else [], "terminated": terminated}
    if not record:
        return stats, None
    rec = {"initial": initial, "layout": env.definition.root_entity.mjcf_model.to_xml_string(),
           "steps": {k: np.stack(v) for k, v in steps.items()},
           "decisions": {k: np.stack(v) for k, v in decisions.items()},
           "attrs": {"task": cfg.task, "controller": cfg.controller, "body": env.body.name, "seed": seed,
                     "start": cfg.start,
                     "return": ret, "length": n, "measure_name": env.task.measure_name, "measure": stats["measure"],
                     "terminated": terminated, "truncated": truncated,
                     "camera_intrinsics": env.camera()["intrinsics"]}}
    return stats, rec


def evaluate(target: str | Path, episodes: int = 50, seed: int = 0, record: bool = False, depth: bool = False,
             progress: bool = True, out_dir: str | Path | None = None) -> dict:
    """`depth`: keep the depth image too (always with `record` on a vision task). Records go
    to `<out_dir>/episodes/` (default: the checkpoint's run folder)."""
    from tqdm import tqdm
    torch.set_num_threads(1)
    agent, cfg, path, env, dec = load_agent(target)
    env.depth = env.vision and (depth or record)  # recorded vision episodes keep their depth
    run_dir = Path(out_dir) if out_dir is not None else path.parent.parent
    ck_sha = file_sha256(path)
    library = repo_relative(dec.path) if hasattr(dec, "path") else ""  # fragments and query: their library
    library_sha = file_sha256(dec.path) if library else ""
    rows, chosen = [], set()
    for i in tqdm(range(episodes), desc="eval-hl", disable=not progress, leave=False):
        s = episode_seed(seed, i)
        stats, rec = run_episode(agent, cfg, env, dec, s, record=record, policy_seed=s)
        rows.append(stats)
        chosen.update(stats["chosen"])
        if rec is not None:
            rec["attrs"].update(checkpoint=repo_relative(path), checkpoint_sha256=ck_sha,
                                fragments=library, fragments_sha256=library_sha)
            write_record(run_dir / "episodes" / f"episode_{s}.h5", rec["attrs"], rec["initial"], rec["layout"],
                         rec["steps"], rec["decisions"])
    returns = [r["return"] for r in rows]
    out = {"task": cfg.task, "controller": cfg.controller, "start": cfg.start, "checkpoint": str(path),
           "episodes": episodes, "seed": seed,
           "mean_return": float(np.mean(returns)), "return_ci95": bootstrap_ci(returns, seed=seed),
           "mean_length": float(np.mean([r["length"] for r in rows])),
           env.task.measure_name: float(np.mean([r["measure"] for r in rows])),
           "decisions_per_episode": float(np.mean([r["decisions"] for r in rows]))}
    if dec.discrete:
        out["fragments_used" if cfg.controller in ("fragments", "query") else "behaviours_used"] = \
            f"{len(chosen)}/{dec.num_actions}"
    if library:
        out["fragments"] = library
    if record:
        out["records"] = str(run_dir / "episodes")
    env.close()
    return out


def resimulate(record: dict) -> dict:
    """Re-run a recorded episode from its seed (layout and start state) and its recorded
    high-level actions; returns the rewards and whether the start state matched."""
    from hvc_core.highlevel.controllers import make_controller, body_of
    from hvc_core.tasks import TaskEnv, make_task
    a = record["attrs"]
    env = TaskEnv(make_task(a["task"]), body=body_of(a["controller"]), vision=False,
                  start=a.get("start") or "reference", seed=0)  # records before `start` was kept: reference
    name = "fragments" if a["controller"] == "query" else a["controller"]
    env.reset(int(a["seed"]))
    dec = make_controller(name, env, fragments=a.get("fragments") or None)
    dec.reset(int(a["seed"]))
    same_start = bool(np.array_equal(env.data.qpos, record["initial"]["qpos"]))
    steps = record["steps"]
    rewards = []
    for t in np.flatnonzero(steps["decision"]):
        d = dec.step(steps["action"][t])
        rewards += d.rewards
        if d.done:
            break
    env.close()
    return {"rewards": np.array(rewards), "same_start": same_start}
