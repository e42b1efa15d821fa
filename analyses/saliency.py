"""Saliency of the high-level agent's egocentric frame (paper §3.2, Fig. 7).

Every map explains one decision of an evaluation record: the agent's input at the decision
step t is rebuilt from the record (proprioception, previous reward and action, frame), the
LSTM starts from the recorded state before t and runs one step, and the head is scored.

Methods (`method=`):
- "gradient": S_raw = (1/3) Σ_c |∂ log π(a_t | h_t) / ∂ I_c| of the recorded action a_t,
  I the frame in pixel units (0–255), by autograd;
- "integrated_gradients": (1/3) Σ_c |IG_c| (captum, black-frame baseline);
- "smoothgrad": (1/3) Σ_c of captum's NoiseTunnel around Saliency (mean |gradient| over
  noisy copies of the frame);
- "perturbation" (Greydanus et al. 2018): the frame blurred (σ_A = 3 px) under a Gaussian
  mask (σ = 5 px) centred on a grid every 4 px; actor score ½‖π(·|I) − π(·|I')‖², critic
  score (V(I) − V(I'))², bilinearly upsampled to 64×64.
`target="critic"` scores V(h) instead of log π (gradient methods) or π (perturbation).

log π per head: categorical, log_softmax of the masked logits at the recorded action (the
mask is where the recorded probabilities are non-zero, which is what the switching head
masked); Gaussian, log N(a; μ, σ) of the recorded action; query, log softmax(Q(h, key)/T)
of the selected fragment among the recorded candidates (the candidate set held fixed, as
the agent drew it), not the density of the sampled query.

Scale: S = min(g, S_raw) / Z with ONE clip value g and ONE normaliser Z over everything
analysed together (default g = Z = the `clip_percentile` of all raw values); pass `clip`
and `norm` to put maps of other records or runs on the same scale."""
from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

METHODS = ("gradient", "perturbation", "integrated_gradients", "smoothgrad")
TARGETS = ("actor", "critic")
LOG_PROB_OF = {
    "categorical": "log_softmax of the masked logits at the recorded action",
    "gaussian": "log N(a; mu, sigma) of the recorded action",
    "query": "log softmax(Q(h, key)/T) of the selected fragment among the recorded candidates",
}


class DecisionInput:
    """One decision i of a record rebuilt as the agent's input; its methods map a batch of
    frames (N, 64, 64, 3), float pixel units, to the head's outputs at that decision."""

    def __init__(self, agent, record: dict, i: int):
        steps, dec = record["steps"], record["decisions"]
        if agent.encoder is None or "frame" not in steps:
            raise ValueError(f"{record.get('path', 'record')}: saliency needs the egocentric frame; task "
                             f"{record['attrs'].get('task')!r} has no camera")
        t = int(dec["step"][i])
        head = agent.cfg.head
        self._bind(agent, i, t, steps["proprio"][t], steps["prev_reward"][t], steps["prev_action"][t],
                   (steps["h"][t], steps["c"][t]), steps["frame"][t], steps["action"][t],
                   dec["probs"][i] > 0 if head == "categorical" else None,
                   dec["candidates"][i] if head == "query" else None)

    @classmethod
    def of_step(cls, agent, proprio, prev_reward, prev_action, state, frame, action, mask=None, candidates=None):
        """A decision outside any record (a live rollout): the agent's inputs at the step, the
        LSTM state (h, c) before it, the frame, the action to explain and (categorical) the
        action mask or (query) the candidates it was drawn from."""
        x = cls.__new__(cls)
        x._bind(agent, -1, -1, proprio, prev_reward, prev_action, state, frame, action, mask, candidates)
        return x

    def _bind(self, agent, i, t, proprio, prev_reward, prev_action, state, frame, action, mask, candidates):
        f32 = torch.float32
        self.agent, self.i, self.t = agent, i, t
        self.proprio = torch.as_tensor(np.asarray(proprio), dtype=f32)
        self.prev_reward = torch.tensor(float(prev_reward), dtype=f32)
        self.prev_action = torch.as_tensor(np.asarray(prev_action), dtype=f32)
        self.state = tuple(torch.as_tensor(np.asarray(s), dtype=f32).reshape(-1) for s in state)
        self.frame = torch.as_tensor(np.asarray(frame), dtype=f32)
        self.action = action
        self.mask = None if mask is None else torch.as_tensor(np.asarray(mask, bool))
        if candidates is not None:
            self.candidates = torch.as_tensor(np.asarray(candidates))
            hit = np.flatnonzero(np.asarray(candidates) == int(action))
            if not len(hit):
                raise ValueError(f"decision {i}: the selected fragment is not among the recorded candidates")
            self.selected = int(hit[0])

    def core(self, frames: torch.Tensor) -> torch.Tensor:
        """LSTM output (N, lstm) after one step from the recorded state."""
        n = frames.shape[0]
        rep = lambda x: x.reshape(1, 1, -1).expand(1, n, -1)  # noqa: E731
        state = tuple(s.reshape(1, 1, -1).expand(1, n, -1).contiguous() for s in self.state)
        out, _ = self.agent.unroll(rep(self.proprio), frames.unsqueeze(0), self.prev_reward.expand(1, n),
                                   rep(self.prev_action), state)
        return out[0]

    def _candidate_q(self, h):
        ag = self.agent
        keys = ag.keys[self.candidates]
        k = len(self.candidates)
        return ag.q_value(h.unsqueeze(1).expand(-1, k, -1), keys.unsqueeze(0).expand(h.shape[0], -1, -1))

    def log_prob(self, frames: torch.Tensor) -> torch.Tensor:
        """log π(a_t | h_t) of the recorded action, (N,)."""
        from hvc_core.highlevel.agent import gaussian_log_prob
        ag, h = self.agent, self.core(frames)
        head = ag.cfg.head
        if head == "categorical":
            return torch.log_softmax(ag.masked_logits(h, self.mask), -1)[:, int(self.action)]
        if head == "gaussian":
            mu, sigma = ag.gaussian(h)
            a = torch.as_tensor(np.asarray(self.action), dtype=torch.float32)
            return gaussian_log_prob(a, mu, sigma)
        return torch.log_softmax(self._candidate_q(h) / ag.cfg.query_temperature, -1)[:, self.selected]

    def policy(self, frames: torch.Tensor) -> torch.Tensor:
        """π(·|I) as a vector (N, K): probabilities; (μ, σ); or the candidates' selection probabilities."""
        ag, h = self.agent, self.core(frames)
        head = ag.cfg.head
        if head == "categorical":
            return torch.softmax(ag.masked_logits(h, self.mask), -1)
        if head == "gaussian":
            return torch.cat(ag.gaussian(h), -1)
        return torch.softmax(self._candidate_q(h) / ag.cfg.query_temperature, -1)

    def value(self, frames: torch.Tensor) -> torch.Tensor:
        return self.agent.v(self.core(frames))


# --- raw maps --------------------------------------------------------------------------------
def gradient_map(x: DecisionInput, target: str = "actor") -> np.ndarray:
    """(1/3) Σ_c |∂ objective / ∂ I_c| by autograd, (64, 64)."""
    frame = x.frame.clone().unsqueeze(0).requires_grad_(True)
    obj = (x.log_prob if target == "actor" else x.value)(frame).sum()
    (grad,) = torch.autograd.grad(obj, frame)
    return grad[0].abs().sum(-1).div(3.0).numpy()


def _captum_map(x: DecisionInput, method: str, target: str, ig_steps: int = 32, nt_samples: int = 16,
                nt_stdev: float = 0.1 * 255) -> np.ndarray:
    from captum.attr import IntegratedGradients, NoiseTunnel, Saliency
    fn = x.log_prob if target == "actor" else x.value
    frame = x.frame.unsqueeze(0)
    if method == "integrated_gradients":
        attr = IntegratedGradients(fn).attribute(frame, baselines=torch.zeros_like(frame), n_steps=ig_steps)
    else:
        attr = NoiseTunnel(Saliency(fn)).attribute(frame, nt_type="smoothgrad", nt_samples=nt_samples,
                                                   stdevs=nt_stdev, abs=True)
    return attr[0].detach().abs().sum(-1).div(3.0).numpy()


def _gaussian_masks(size: int, stride: int, sigma: float) -> tuple[torch.Tensor, int]:
    """Masks (G², size, size), max 1, centred on a grid every `stride` px (cell centres)."""
    centres = torch.arange(stride / 2, size, stride)
    yy, xx = torch.meshgrid(torch.arange(size, dtype=torch.float32), torch.arange(size, dtype=torch.float32),
                            indexing="ij")
    cy, cx = torch.meshgrid(centres, centres, indexing="ij")
    d2 = (yy[None] - cy.reshape(-1, 1, 1)) ** 2 + (xx[None] - cx.reshape(-1, 1, 1)) ** 2
    return torch.exp(-d2 / (2 * sigma ** 2)), len(centres)


def perturbation_map(x: DecisionInput, target: str = "actor", stride: int = 4, sigma: float = 5.0,
                     blur_sigma: float = 3.0, batch: int = 64) -> np.ndarray:
    """Greydanus et al.'s perturbation saliency, (64, 64)."""
    import kornia
    img = x.frame.permute(2, 0, 1).unsqueeze(0)  # (1, 3, H, W)
    k = 2 * math.ceil(3 * blur_sigma) + 1
    blurred = kornia.filters.gaussian_blur2d(img, (k, k), (blur_sigma, blur_sigma), border_type="reflect")
    size = img.shape[-1]
    masks, g = _gaussian_masks(size, stride, sigma)
    fn = x.policy if target == "actor" else x.value
    with torch.no_grad():
        ref = fn(x.frame.unsqueeze(0))
        scores = []
        for m in masks.split(batch):
            m = m.unsqueeze(1)  # (b, 1, H, W)
            pert = (img * (1 - m) + blurred * m).permute(0, 2, 3, 1)
            diff = fn(pert) - ref
            scores.append(0.5 * diff.pow(2).sum(-1) if target == "actor" else diff.pow(2))
        s = torch.cat(scores).reshape(1, 1, g, g)
        return F.interpolate(s, size=(size, size), mode="bilinear", align_corners=False)[0, 0].numpy()


def raw_maps(agent, record: dict, method: str = "gradient", target: str = "actor", decisions=None, **kw) -> dict:
    """Unscaled maps (decisions, 64, 64) of one record (or of the decision indices
    `decisions`), with their steps and the recomputed log π of each recorded action (a
    check that the rebuild matches the record)."""
    if method not in METHODS:
        raise ValueError(f"method {method!r}: expected one of {', '.join(METHODS)}")
    if target not in TARGETS:
        raise ValueError(f"target {target!r}: expected one of {', '.join(TARGETS)}")
    maps, logp = [], []
    index = np.arange(len(record["decisions"]["step"]))
    index = index if decisions is None else index[decisions]
    for i in index:
        x = DecisionInput(agent, record, int(i))
        with torch.no_grad():
            logp.append(float(x.log_prob(x.frame.unsqueeze(0))[0]))
        if method == "gradient":
            maps.append(gradient_map(x, target))
        elif method == "perturbation":
            maps.append(perturbation_map(x, target, **kw))
        else:
            maps.append(_captum_map(x, method, target, **kw))
    size = agent.cfg.image_size
    return {"raw": np.stack(maps) if maps else np.zeros((0, size, size), np.float32),
            "steps": record["decisions"]["step"][index].astype(int), "decisions": index, "log_prob": np.array(logp)}


# --- one scale ------------------------------------------------------------------------------
def shared_scale(raws: list[np.ndarray], clip_percentile: float = 99, clip: float | None = None,
                 norm: float | None = None) -> tuple[float, float]:
    """(g, Z): the clip value (default the percentile of every raw value) and the normaliser (default g)."""
    if clip is None:
        vals = np.concatenate([np.ravel(r) for r in raws]) if raws else np.zeros(1)
        clip = float(np.percentile(vals, clip_percentile)) if vals.size else 0.0
    norm = float(clip) if norm is None else float(norm)
    if norm < clip:
        raise ValueError(f"norm {norm} is below clip {clip}: maps would exceed 1")
    return float(clip), norm


def apply_scale(raw: np.ndarray, clip: float, norm: float) -> np.ndarray:
    """S = min(g, S_raw) / Z, in [0, 1] (all zeros where Z is 0)."""
    if norm <= 0:
        return np.zeros_like(raw, dtype=np.float32)
    return (np.minimum(raw, clip) / norm).astype(np.float32)


def saliency(agent, record: dict, method: str = "gradient", clip_percentile: float = 99, clip: float | None = None,
             norm: float | None = None, target: str = "actor", **kw) -> dict:
    """Maps (decisions, 64, 64) in [0, 1] of one record on one scale; see the module docstring."""
    r = raw_maps(agent, record, method, target, **kw)
    g, z = shared_scale([r["raw"]], clip_percentile, clip, norm)
    return {**r, "maps": apply_scale(r["raw"], g, z), "clip": g, "norm": z, "method": method, "target": target,
            "log_prob_of": LOG_PROB_OF[agent.cfg.head]}


def saliency_set(agent, records: list[dict], method: str = "gradient", clip_percentile: float = 99,
                 clip: float | None = None, norm: float | None = None, target: str = "actor", **kw) -> list[dict]:
    """`saliency` of several records of one agent with ONE clip value and normaliser over all."""
    rs = [raw_maps(agent, rec, method, target, **kw) for rec in records]
    g, z = shared_scale([r["raw"] for r in rs], clip_percentile, clip, norm)
    return [{**r, "maps": apply_scale(r["raw"], g, z), "clip": g, "norm": z, "method": method, "target": target,
             "log_prob_of": LOG_PROB_OF[agent.cfg.head]} for r in rs]


def randomised(agent, seed: int = 20_181):
    """A copy of the agent with every layer re-initialised (the model-randomisation sanity
    check of Adebayo et al. 2018: maps that survive it do not explain the trained weights).
    The seed must differ from the run's: agents are built under torch.manual_seed(run seed),
    so that seed would re-create the untrained weights exactly."""
    torch.manual_seed(seed)
    out = copy.deepcopy(agent)
    for m in out.modules():
        if m is not out and hasattr(m, "reset_parameters"):
            m.reset_parameters()
    return out.requires_grad_(False)


# --- pictures -------------------------------------------------------------------------------
_ANCHORS = np.array([[0, 0, 4], [87, 16, 110], [188, 55, 84], [249, 142, 9], [252, 255, 164]], np.float32) / 255
LUT = np.stack([np.interp(np.linspace(0, 1, 256), np.linspace(0, 1, len(_ANCHORS)), _ANCHORS[:, c])
                for c in range(3)], -1).astype(np.float32)  # an inferno-like colour map, 256 × RGB


def colourise(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] → uint8 RGB through the LUT."""
    idx = np.clip(np.nan_to_num(np.asarray(values, np.float32)) * 255, 0, 255).round().astype(int)
    return (LUT[idx] * 255).round().astype(np.uint8)


def smooth(map_: np.ndarray, sigma: float = 1.0) -> np.ndarray:
    """Gaussian smoothing of a map (kornia)."""
    import kornia
    if sigma <= 0:
        return np.asarray(map_, np.float32)
    k = 2 * math.ceil(3 * sigma) + 1
    m = torch.as_tensor(np.asarray(map_, np.float32))[None, None]
    return kornia.filters.gaussian_blur2d(m, (k, k), (sigma, sigma), border_type="reflect")[0, 0].numpy()


def overlay(frame: np.ndarray, map_: np.ndarray, alpha: float = 0.7, sigma: float = 1.0) -> np.ndarray:
    """The frame with the (smoothed) map blended in, opacity ∝ saliency; uint8 RGB."""
    m = np.clip(smooth(map_, sigma), 0, 1)
    a = alpha * m[..., None]
    out = np.asarray(frame, np.float32) / 255 * (1 - a) + LUT[(m * 255).round().astype(int)] * a
    return (np.clip(out, 0, 1) * 255).round().astype(np.uint8)


def saliency_frames(record: dict, maps: np.ndarray, steps: np.ndarray | None = None, scale: int = 4) -> list:
    """Per control step: the frame beside its overlay with the latest decision's map, upscaled."""
    frames = record["steps"]["frame"]
    steps = record["decisions"]["step"] if steps is None else np.asarray(steps)
    out = []
    for t in range(len(frames)):
        k = np.searchsorted(steps, t, side="right") - 1
        ov = overlay(frames[t], maps[k]) if k >= 0 else frames[t]
        pair = np.concatenate([frames[t], ov], axis=1)
        out.append(np.repeat(np.repeat(pair, scale, 0), scale, 1))
    return out


def saliency_video(record: dict, maps: np.ndarray, out: str | Path, steps: np.ndarray | None = None,
                   fps: float = 30.0, scale: int = 4) -> Path:
    """An mp4 of the episode's frames beside the saliency overlay."""
    from hvc_core.mocap.playback import write_video
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_video(out, saliency_frames(record, maps, steps, scale), fps)
    return out
