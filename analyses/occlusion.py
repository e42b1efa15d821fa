"""A counterfactual check of the saliency maps: occlude the salient region of every frame the
agent sees, closed loop, and measure how its decisions and return change, against a control
occlusion of equal area elsewhere.

Episode: rebuilt from its record as `resimulate` does (task, controller, fragment library and
seed give the layout and start state; the start qpos is checked against the record's), with
the camera on. The agent acts closed loop, greedily (its head's mode: argmax; the mean; the
best-Q candidate nearest the mean query), or with `greedy=False` sampling from `seed`
(default the record's, which reproduces the recorded episode). Every egocentric frame passes
through `mask_fn(frame, step)` before the encoder sees it.

Salient occlusion, on the fly (occluded runs diverge from the recorded one): at each decision
step the gradient saliency (1/3) Σ_c |∂ log π(a*) / ∂ I_c| of the still unoccluded frame under
the run's own LSTM state, a* the action the agent would take greedily on it; its top
`fraction` pixels are occluded in that frame and every frame up to the next decision (the same
pixels). Control: that pixel set shifted by a random (dy, dx), each in [16, 48] px, wrapping
(seeded: equal area and shape, elsewhere); or `control="random"` (uniform pixels), `"least"`
(the least salient). Fill: the frame blurred (kornia, σ = 3 px, the perturbation saliency's
blur) or `fill="mean"` (its mean colour). Beside decisions and return: the drop in log π(a*)
the occlusion causes on each decision frame, the LSTM state held fixed."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

CONDITIONS = ("none", "salient", "control")
CONTROLS = ("shift", "random", "least")
FILLS = ("blur", "mean")


@dataclasses.dataclass
class StepInput:
    """What the agent is about to read at control step `step`, besides the frame."""
    step: int
    decision: bool  # a new action is taken after this frame
    proprio: np.ndarray
    prev_reward: float
    prev_action: np.ndarray
    state: tuple  # LSTM (h, c) before the step
    action_mask: np.ndarray | None


# --- masks -----------------------------------------------------------------------------------
def salient_mask(maps: np.ndarray, fraction: float = 0.1) -> np.ndarray:
    """Per map (…, H, W), the round(fraction·H·W) highest pixels as a bool mask (ties: by
    pixel order)."""
    maps = np.asarray(maps)
    flat = maps.reshape(-1, maps.shape[-2] * maps.shape[-1])
    k = int(math.floor(fraction * flat.shape[1] + 0.5))
    out = np.zeros(flat.shape, bool)
    top = np.argsort(-flat, axis=1, kind="stable")[:, :k]
    np.put_along_axis(out, top, True, axis=1)
    return out.reshape(maps.shape)


def control_mask(mask: np.ndarray, map_: np.ndarray, rng: np.random.Generator, how: str = "shift") -> np.ndarray:
    """A mask of the same area as `mask` (H, W) elsewhere: shifted by a random offset, random
    pixels, or the least salient pixels of `map_`."""
    if how == "shift":
        dy, dx = rng.integers(16, 49, size=2)
        return np.roll(mask, (int(dy), int(dx)), axis=(0, 1))
    k, n = int(mask.sum()), mask.size
    out = np.zeros(n, bool)
    out[rng.choice(n, k, replace=False) if how == "random" else np.argsort(np.ravel(map_), kind="stable")[:k]] = True
    return out.reshape(mask.shape)


def occlude(frame: np.ndarray, mask: np.ndarray, fill: str = "blur", sigma: float = 3.0) -> np.ndarray:
    """The frame (H, W, 3) uint8 with the masked pixels replaced by its blur or mean colour."""
    f = np.asarray(frame, np.float32)
    if fill == "mean":
        filler = np.broadcast_to(f.reshape(-1, 3).mean(0), f.shape)
    else:
        import kornia
        k = 2 * math.ceil(3 * sigma) + 1
        img = torch.as_tensor(f).permute(2, 0, 1)[None]
        filler = kornia.filters.gaussian_blur2d(img, (k, k), (sigma, sigma), border_type="reflect")[0]
        filler = filler.permute(1, 2, 0).numpy()
    out = np.where(mask[..., None], filler, f)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def greedy_action(agent, x):
    """The action the agent takes greedily at decision input x on its frame, and (query head)
    the candidates it chose among."""
    with torch.no_grad():
        h = x.core(x.frame.unsqueeze(0))
        if agent.cfg.head == "categorical":
            return int(agent.masked_logits(h, x.mask)[0].argmax()), None
        mu = agent.gaussian(h)[0][0]
        if agent.cfg.head == "gaussian":
            return mu.numpy(), None
        cand = agent.nearest_keys(mu)
        q = agent.q_value(h.expand(len(cand), -1), agent.keys[cand])
        return int(cand[int(q.argmax())]), cand.numpy()


def step_saliency(agent, inp: StepInput, frame: np.ndarray) -> tuple[np.ndarray, object]:
    """Gradient map (H, W) of one live decision for the action the agent would take greedily
    on `frame`, and that decision's input (a DecisionInput whose `action` is that action)."""
    from analyses.saliency import DecisionInput, gradient_map
    args = (agent, inp.proprio, inp.prev_reward, inp.prev_action, inp.state, frame)
    action, cand = greedy_action(agent, DecisionInput.of_step(*args, None, mask=inp.action_mask))
    x = DecisionInput.of_step(*args, action, mask=inp.action_mask, candidates=cand)
    return gradient_map(x), x


class SaliencyOcclusion:
    """mask_fn occluding, from each decision to the next, the top `fraction` of the decision
    frame's saliency (where="salient") or a control mask of equal area (where="control");
    keeps every decision's map and mask, the drop in log π(a*) the occlusion causes on the
    decision frame (same LSTM state) and (control) the overlap with the salient pixels."""

    def __init__(self, agent, fraction: float = 0.1, where: str = "salient", seed=0, control: str = "shift",
                 fill: str = "blur"):
        if where not in CONDITIONS[1:]:
            raise ValueError(f"where {where!r}: expected salient or control")
        if control not in CONTROLS or fill not in FILLS:
            raise ValueError(f"control {control!r} / fill {fill!r}: expected one of {CONTROLS} / {FILLS}")
        self.agent, self.fraction, self.where, self.control, self.fill = agent, fraction, where, control, fill
        self.rng = np.random.default_rng(seed)
        self.pending, self.current = None, None
        self.maps, self.masks, self.overlap, self.logp_drop = [], [], [], []

    def see(self, inp: StepInput) -> None:
        if inp.decision:
            self.pending = inp

    def __call__(self, frame: np.ndarray, step: int) -> np.ndarray:
        if self.pending is not None:
            map_, x = step_saliency(self.agent, self.pending, frame)
            self.pending = None
            mask = salient_mask(map_, self.fraction)
            if self.where == "control":
                ctl = control_mask(mask, map_, self.rng, self.control)
                self.overlap.append(float((ctl & mask).sum() / max(mask.sum(), 1)))
                mask = ctl
            self.maps.append(map_)
            self.masks.append(mask)
            self.current = mask
            out = occlude(frame, mask, self.fill)
            with torch.no_grad():
                lp = x.log_prob(torch.stack([x.frame, torch.as_tensor(out, dtype=torch.float32)]))
            self.logp_drop.append(float(lp[0] - lp[1]))
            return out
        return occlude(frame, self.current, self.fill) if self.current is not None else frame


# --- rollouts --------------------------------------------------------------------------------
def needs_frames(record: dict) -> None:
    from analyses.records_io import AnalysisInputError
    if "frame" not in record["steps"]:
        raise AnalysisInputError(f"{record.get('path', 'record')}: occlusion needs egocentric frames; task "
                                 f"{record['attrs'].get('task')!r} has no camera (record a vision task: walls, "
                                 f"gaps, forage)")


def episode_env(record: dict):
    """(task env with camera, decision env) of a record, built as `resimulate` builds them."""
    from hvc_core.highlevel.controllers import body_of, make_controller
    from hvc_core.tasks import TaskEnv, make_task
    needs_frames(record)
    a = record["attrs"]
    env = TaskEnv(make_task(a["task"]), body=body_of(a["controller"]), vision=True, seed=0)
    env.reset(int(a["seed"]))
    name = "fragments" if a["controller"] == "query" else a["controller"]
    return env, make_controller(name, env, fragments=a.get("fragments") or None)


def _agent(agent_or_checkpoint):
    if isinstance(agent_or_checkpoint, torch.nn.Module):
        return agent_or_checkpoint
    from hvc_core.highlevel.evaluate import load_agent
    agent, *_ = load_agent(agent_or_checkpoint)
    return agent.eval()


def occluded_rollout(agent_or_checkpoint, record: dict, mask_fn=None, seed: int | None = None, greedy: bool = True,
                     max_steps: int | None = None, frames: bool = False, env=None) -> dict:
    """The record's episode start, the agent acting closed loop on frames passed through
    `mask_fn(frame, step) -> frame` (None: unchanged; a mask_fn with a `see` method is given
    each step's StepInput first). `env`: a (task env, decision env) pair to reuse.
    Returns per decision the step and action, the return, length and, with `frames`, the
    frames seen."""
    from analyses.records_io import AnalysisInputError
    from hvc_core.highlevel.agent import Policy, agent_proprio
    agent = _agent(agent_or_checkpoint)
    if agent.encoder is None:
        raise AnalysisInputError(f"{record.get('path', 'record')}: occlusion needs an agent that sees frames")
    own = env is None
    task_env, dec = episode_env(record) if own else env
    s = int(record["attrs"]["seed"])
    try:
        obs = dec.reset(s)
        if not np.array_equal(task_env.data.qpos, record["initial"]["qpos"]):
            raise AnalysisInputError(f"{record.get('path', 'record')}: the rebuilt start state differs from the "
                                     f"recorded one (seed {s})")
        pol = Policy(agent, seed=s if seed is None else int(seed), greedy=greedy)
        see = getattr(mask_fn, "see", None)
        steps, actions, seen_frames, changed = [], [], [], []
        ret, n, need, queue, cut = 0.0, 0, True, [], False
        while True:
            frame = obs["egocentric"]
            if see is not None:
                see(StepInput(n, need, agent_proprio(obs), pol.prev_reward, pol.prev_action.copy(), pol.state,
                              dec.action_mask() if need and dec.discrete else None))
            seen = frame if mask_fn is None else np.asarray(mask_fn(frame, n))
            if seen.shape != frame.shape:
                raise ValueError(f"mask_fn returned shape {seen.shape} for a frame of shape {frame.shape}")
            seen = np.clip(np.round(seen), 0, 255).astype(np.uint8) if seen.dtype != np.uint8 else seen
            changed.append(float(np.any(seen != frame, -1).mean()))
            if frames:
                seen_frames.append(seen)
            pol.observe({**obs, "egocentric": seen})
            new = need
            if new:
                act = pol.act(dec.action_mask() if dec.discrete else None)
                d = dec.step(act["action"])
                queue = list(zip(d.observations, d.rewards, d.decision_next))
                steps.append(n)
                actions.append(act["action"])
            obs, r, need = queue.pop(0)
            pol.record(r, act["prev_action"] if new else None)
            ret += r
            n += 1
            if not queue and d.done:
                break
            if max_steps is not None and n >= max_steps:
                cut = True
                break
    finally:
        if own:
            task_env.close()
    out = {"steps": np.array(steps), "actions": [int(a) for a in actions] if dec.discrete else np.array(actions),
           "return": float(ret), "length": n, "terminated": bool(d.terminated and not cut), "cut": cut,
           "policy": "greedy" if greedy else f"sampled (seed {s if seed is None else int(seed)})",
           "pixels_changed": float(np.mean(changed))}
    if frames:
        out["frames"] = np.stack(seen_frames)
    return out


def _changed(base: list, other: list) -> tuple[int, int, int | None]:
    """Decisions differing at the same index over the common prefix: (changed, compared, first)."""
    m = min(len(base), len(other))
    diff = [i for i in range(m) if not np.array_equal(base[i], other[i])]
    return len(diff), m, (diff[0] if diff else None)


def _record_row(agent, rec: dict, env, fraction, seed, control, fill, max_steps, keep_frames) -> dict:
    s = int(rec["attrs"]["seed"])
    occ = {"none": None, "salient": SaliencyOcclusion(agent, fraction, "salient", fill=fill),
           "control": SaliencyOcclusion(agent, fraction, "control", seed=[seed, s], control=control, fill=fill)}
    runs = {c: occluded_rollout(agent, rec, o, max_steps=max_steps, frames=keep_frames, env=env)
            for c, o in occ.items()}
    row = {"record": rec.get("path"), "seed": s, "control_seed": [seed, s],
           "recorded_return": float(rec["attrs"].get("return", np.nan))}
    for c, r in runs.items():
        ch, m, first = _changed(runs["none"]["actions"], r["actions"])
        drop = occ[c].logp_drop if occ[c] is not None else []
        row[c] = {"return": r["return"], "length": r["length"], "decisions": len(r["actions"]),
                  "steps": r["steps"], "actions": r["actions"], "changed": ch, "compared": m, "first_change": first,
                  "pixels_changed": r["pixels_changed"], "logp_drop": drop,
                  "mean_logp_drop": float(np.mean(drop)) if drop else 0.0}
        if keep_frames:
            row[c]["frames"] = r["frames"]
    row["control"]["overlap_with_salient"] = float(np.mean(occ["control"].overlap)) if occ["control"].overlap else 0.0
    return row


def _compare(a: float, b: float) -> str:
    return "salient > control" if a > b else ("salient < control" if a < b else "salient = control")


def occlusion_check(agent, records: list[dict], fraction: float = 0.1, seed: int = 0, control: str = "shift",
                    fill: str = "blur", max_steps: int | None = None, keep_frames: bool = False) -> dict:
    """Per record three greedy closed-loop runs from its start (none, salient, control
    occlusion); per condition the mean return and length, the share of decisions that differ
    from the unoccluded run's at the same index (pooled over the common prefixes), the mean
    |return − unoccluded return| and the mean log π drop; the per-record rows; which way the
    claim went; provenance. `agent` None: the records' own."""
    from analyses.records_io import agent_of, checkpoint_of, one_checkpoint, provenance
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    for rec in records:
        needs_frames(rec)
    ck_sha = one_checkpoint(records)
    agent = agent_of(records[0]) if agent is None else _agent(agent)
    rows, envs = [], {}
    try:
        for rec in records:
            key = tuple(rec["attrs"].get(k) for k in ("task", "controller", "fragments"))
            env = envs[key] = envs.get(key) or episode_env(rec)
            rows.append(_record_row(agent, rec, env, fraction, seed, control, fill, max_steps, keep_frames))
    finally:
        for e, _ in envs.values():
            e.close()
    base = np.array([r["none"]["return"] for r in rows])
    table = []
    for c in CONDITIONS:
        ch, m = sum(r[c]["changed"] for r in rows), sum(r[c]["compared"] for r in rows)
        drops = [v for r in rows for v in r[c]["logp_drop"]]
        table.append({"condition": c, "mean_return": float(np.mean([r[c]["return"] for r in rows])),
                      "mean_length": float(np.mean([r[c]["length"] for r in rows])),
                      "decisions_changed": ch / m if m else 0.0, "changed": ch, "compared": m,
                      "mean_abs_return_change": float(np.mean(np.abs([r[c]["return"] for r in rows] - base))),
                      "mean_logp_drop": float(np.mean(drops)) if drops else 0.0})
    sal, ctl = table[1], table[2]
    direction = {k: _compare(sal[k], ctl[k]) for k in ("decisions_changed", "mean_abs_return_change", "mean_logp_drop")}
    wins = sum(direction[k] == "salient > control" for k in ("decisions_changed", "mean_abs_return_change"))
    if not any(t[k] for t in (sal, ctl) for k in ("changed", "mean_abs_return_change")):
        verdict = "no change (neither occlusion changed a decision or the return)"
    else:
        verdict = "holds" if wins == 2 else ("does not hold" if wins == 0 else "mixed")
    prov = {**provenance(records), "checkpoint": str(checkpoint_of(records[0])), "checkpoint_sha256": ck_sha,
            "episode_seeds": [r["seed"] for r in rows], "seed": seed, "fraction": fraction,
            "pixels_per_decision": int(math.floor(fraction * agent.cfg.image_size ** 2 + 0.5)), "control": control,
            "fill": fill, "policy": "greedy", "max_steps": max_steps,
            "saliency": "gradient of log pi of the greedy action at each decision, on the fly"}
    return {"fraction": fraction, "conditions": table, "direction": direction, "verdict": verdict,
            "claim": "the agent relies on the salient region: salient occlusion changes decisions and return more "
                     "than the control occlusion (the verdict; mean_logp_drop, the drop in log pi of the greedy "
                     "action on each occluded decision frame, is reported beside it)", "records": rows,
            "provenance": prov}
