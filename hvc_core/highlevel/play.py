"""`hvc tasks play`: a task driven through a controller by a uniform-random high level (over
the permitted actions), the floor every trained agent is judged against; optionally a
video of the third-person and the 64×64 egocentric views side by side."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from hvc_core.highlevel.controllers import body_of, make_controller
from hvc_core.tasks import make_task, TaskEnv


VIDEO_FRAMES = 300  # the video shows episodes from the first on until it holds this many steps


def bootstrap_ci(values, level: float = 0.95, samples: int = 2000, seed: int = 0) -> list[float]:
    """Percentile bootstrap confidence interval of the mean."""
    v = np.asarray(values, float)
    if len(v) == 0:
        return [float("nan"), float("nan")]
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, len(v), (samples, len(v)))].mean(axis=1)
    a = (1 - level) / 2
    return [float(np.quantile(means, a)), float(np.quantile(means, 1 - a))]


def episode_seed(seed: int, i: int) -> int:
    """The layout-and-start seed of episode i of a run seeded `seed`: the same for the random
    floor (`tasks play`), the evaluation (`eval-hl`) and the actors, so that a floor and an
    agent evaluated with one seed meet the same episodes."""
    return (seed * 1_000_003 + i) % 2 ** 32


def repo_relative(path: str | Path) -> str:
    """A path inside the repository as relative to it (shipped files name themselves so)."""
    from hvc_core.highlevel.controllers import REPO_ROOT
    p = Path(path).resolve()
    try:
        return str(p.relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def random_action(dec, rng: np.random.Generator):
    """A uniform-random action: a permitted discrete action, or uniform in the box."""
    if dec.discrete:
        return int(rng.choice(np.flatnonzero(dec.action_mask())))
    return rng.uniform(dec.low, dec.high, dec.num_actions)


def play(task: str, controller: str, episodes: int = 10, seed: int = 0, fragments: str | None = None,
         video: str | Path | None = None, progress: bool = True, start: str = "reference") -> dict:
    """Episodes of a random high level; returns the summary of `hvc tasks play --json`.
    The video holds the first episodes, up to `VIDEO_FRAMES` control steps."""
    t = make_task(task)
    env = TaskEnv(t, body=body_of(controller), vision=t.vision or video is not None, start=start, seed=seed)
    dec = make_controller(controller, env, fragments=fragments)
    rng = np.random.default_rng(seed)
    returns, lengths, decisions, measures = [], [], [], []
    frames = []
    third = None
    if video is not None:
        from hvc_core.sim.render import tracking_camera
    bar = tqdm(range(episodes), desc=f"{task}/{controller}", disable=not progress, leave=False)
    for ep in bar:
        dec.reset(episode_seed(seed, ep))
        if video is not None:
            third = tracking_camera(env.model, 192, 192) if third is None else third
            third.rebind(env.model)
            third.camera.trackbodyid = env.sim.root_body
            if t.name in ("forage", "heterogeneous_forage"):  # look down into the maze
                third.camera.distance, third.camera.elevation = 3.5, -50.0
        ret = n = nd = 0
        while True:
            d = dec.step(random_action(dec, rng))
            ret += sum(d.rewards)
            n += d.steps
            nd += 1
            if video is not None and len(frames) < VIDEO_FRAMES:
                for o in d.observations:
                    ego = np.kron(o["egocentric"], np.ones((3, 3, 1), np.uint8))
                    frames.append(np.concatenate([third.render(env.data), ego], axis=1))
            if d.done:
                break
        returns.append(ret)
        lengths.append(n)
        decisions.append(nd)
        measures.append(env.measure())
    out = {"task": task, "controller": controller, "policy": "random", "start": start, "episodes": episodes, "seed": seed,
           "mean_return": float(np.mean(returns)), "return_ci95": bootstrap_ci(returns, seed=seed),
           "mean_length": float(np.mean(lengths)), "decisions_per_episode": float(np.mean(decisions)),
           t.measure_name: float(np.mean(measures))}
    if controller == "fragments":
        out["fragments"] = repo_relative(dec.path)
    if video is not None:
        from hvc_core.mocap.playback import write_video
        write_video(Path(video), frames, 1.0 / 0.03)
        out["video"] = str(video)
        third.close()
    env.close()
    return out
