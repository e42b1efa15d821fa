"""`hvc bench refine`: labelled states/s of `refine-ll`'s labellers in process and as 1 and 2
Ray actors (the scaling of its labelling), beside its regression's labels/s."""
from __future__ import annotations

import time

import torch

from hvc_core.skills.labelling import LabellerPool
from hvc_core.skills.refine import RefineConfig, regress
from hvc_core.runs.checkpoint import load_checkpoint
from hvc_core.skills.build import policy_from_checkpoint
from hvc_core.skills.zoo import ZOO_DIR


def bench_refine(skill: str = "run", states: int = 40, search_iterations: int = 2, objective: str = "reward",
                 horizon: int = 1) -> dict:
    path = ZOO_DIR / f"{skill}.pt"
    data = load_checkpoint(path)
    policy, cfg = policy_from_checkpoint(data, path)
    obs_size, action_size = int(data["obs_size"]), int(data["action_size"])
    params = {k: v.clone() for k, v in policy.state_dict().items()}
    torch.set_num_threads(1)

    def rate(actors: int, serial: bool) -> tuple[float, dict]:
        search = RefineConfig(search_iterations=search_iterations, objective=objective, horizon=horizon, actors=actors)
        pool = LabellerPool(cfg, obs_size, action_size, search, serial=serial)
        try:
            pool.label(params, actors, iteration=0)  # warm up: labellers built and stepping
            t = time.perf_counter()
            out = pool.label(params, states * actors, iteration=1)
            return len(out["obs"]) / (time.perf_counter() - t), out
        finally:
            pool.close()

    local, out = rate(1, serial=True)
    r1, _ = rate(1, serial=False)
    r2, _ = rate(2, serial=False)
    policy.requires_grad_(True)
    rcfg = RefineConfig()
    opt = torch.optim.Adam(policy.parameters(), lr=rcfg.lr)
    gen = torch.Generator().manual_seed(0)
    regress(policy, opt, out["obs"], out["act"], 5, rcfg.batch_size, gen)
    t = time.perf_counter()
    updates = 100
    regress(policy, opt, out["obs"], out["act"], updates, rcfg.batch_size, gen)
    fit_rate = updates * rcfg.batch_size / (time.perf_counter() - t)
    return {"skill": skill, "search_iterations": search_iterations, "objective": objective, "horizon": horizon,
            "labelled_states_per_s": local, "search_env_steps_per_state": out["search_env_steps"] / len(out["obs"]),
            "ray_1_labeller_states_per_s": r1, "ray_2_labellers_states_per_s": r2, "scaling_2_over_1": r2 / r1,
            "regression_labels_per_s": fit_rate, "regression_over_labelling": fit_rate / local}
