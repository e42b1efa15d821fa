"""Sweeps (SPEC §9): a spec file → a grid of `train-hl` configurations × seeds, one run
folder each under one sweep folder with an index, run in parallel on Ray; rerunning skips
finished runs and resumes unfinished ones.

Spec (YAML):

    name: fragment_length            # the sweep folder is <out>/<name> unless given
    task: go_to_target
    controller: fragments
    steps: 500000                    # env steps per run
    seeds: [0, 1, 2]
    grid:                            # every combination of these HLConfig fields
      fragments: [hvc_core/data/fragments/core_len1.json, ...]
    labels:                          # optional: a short name per grid value, for folders and plots
      fragments: {hvc_core/data/fragments/core_len1.json: len1, ...}
    set: {log_every: 10000}          # optional: fixed overrides for every run

`index.json` lists every run: its folder, grid values, seed, label and status
(pending / running / finished / failed), rewritten atomically as runs change state.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import yaml

from hvc_core.io import read_json, write_json_atomic

SPEC_KEYS = {"name", "task", "controller", "steps", "seeds", "grid", "labels", "set", "preset"}


class SweepError(ValueError):
    pass


@dataclasses.dataclass(frozen=True)
class SweepRun:
    name: str  # folder name inside the sweep
    params: dict  # HLConfig overrides of this run (grid values and `set`)
    seed: int
    label: str


def load_spec(path: str | Path) -> dict:
    """Read and check a sweep spec; errors name the file and the field."""
    from hvc_core.highlevel.config import HL_CONTROLLERS, HLConfig
    from hvc_core.tasks import TASK_NAMES
    path = Path(path)
    if not path.is_file():
        raise SweepError(f"{path}: no such sweep spec")
    try:
        spec = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise SweepError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(spec, dict):
        raise SweepError(f"{path}: expected a mapping of fields, got {type(spec).__name__}")
    unknown = sorted(set(spec) - SPEC_KEYS)
    if unknown:
        raise SweepError(f"{path}: unknown fields {unknown} (valid: {sorted(SPEC_KEYS)})")
    for key in ("name", "task", "controller", "steps", "seeds"):
        if key not in spec:
            raise SweepError(f"{path}: missing field {key!r}")
    if spec["task"] not in TASK_NAMES:
        raise SweepError(f"{path}: field 'task' is {spec['task']!r} (valid: {', '.join(TASK_NAMES)})")
    grid = spec.get("grid") or {}
    controllers = grid.get("controller", [spec["controller"]])
    for c in controllers:
        if c not in HL_CONTROLLERS:
            raise SweepError(f"{path}: controller {c!r} is not one of {', '.join(HL_CONTROLLERS)}")
    fields = {f.name for f in dataclasses.fields(HLConfig)}
    for k, v in {**grid, **(spec.get("set") or {})}.items():
        if k not in fields:
            raise SweepError(f"{path}: field 'grid/set.{k}' is not a train-hl config key")
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise SweepError(f"{path}: field 'grid.{k}' must be a non-empty list")
    if not isinstance(spec["seeds"], list) or not all(isinstance(s, int) for s in spec["seeds"]):
        raise SweepError(f"{path}: field 'seeds' must be a list of integers")
    if not isinstance(spec["steps"], int) or spec["steps"] < 1:
        raise SweepError(f"{path}: field 'steps' must be a positive integer")
    return spec


def expand(spec: dict) -> list[SweepRun]:
    """Every grid combination × seed, with a folder name from the labels."""
    grid = spec.get("grid") or {}
    labels = spec.get("labels") or {}
    keys = sorted(grid)
    runs = []
    for values in itertools.product(*(grid[k] for k in keys)) if keys else [()]:
        params = dict(zip(keys, values))
        parts = [str(labels.get(k, {}).get(v, Path(str(v)).stem if isinstance(v, str) else v)) for k, v in params.items()]
        label = "-".join(parts) or spec["controller"]
        for seed in spec["seeds"]:
            runs.append(SweepRun(f"{label}-seed{seed}", {**(spec.get("set") or {}), **params}, int(seed), label))
    return runs


def run_config(spec: dict, run: SweepRun):
    from hvc_core.highlevel.config import preset_config
    params = dict(run.params)
    controller = params.pop("controller", spec["controller"])
    return preset_config(spec["task"], controller, spec.get("preset"), steps=spec["steps"], seed=run.seed, **params)


def run_status(folder: Path, steps: int) -> str:
    """finished (a checkpoint at ≥ steps), started (checkpoints, fewer steps) or pending."""
    from hvc_core.runs.checkpoint import list_checkpoints
    ckpts = list_checkpoints(folder)
    if not ckpts:
        return "pending"
    done = int(ckpts[-1].stem.split("_")[1])
    return "finished" if done >= steps else "started"


def share_runs(spec: dict, root: Path, other: str | Path, chosen: set[int], only: list[str] | None) -> list[str]:
    """Copy into `root` the finished runs of another sweep (a run or shipped folder) whose saved
    config is exactly the one a run of this spec would be trained with (the same fragment
    library by sha256): e.g. fragment_count's dup1 is fragment_length's len3. Each shared
    run keeps its metric log and config, and its index entry says where it came from
    (`shared_from`); a later sweep treats it as finished. Returns the runs shared."""
    import shutil
    from hvc_core.highlevel.trainer import saved_config
    other = Path(other)
    index = read_json(other / "index.json", "sweep index")
    finished = {}
    for r in index["runs"]:
        cfg_path = other / r["folder"] / "config.json"
        if r["status"] == "finished" and cfg_path.is_file() and (other / r["folder"] / "metrics.jsonl").is_file():
            finished[json.dumps(read_json(cfg_path, "run config"), sort_keys=True)] = r
    shared = []
    for run in expand(spec):
        if run.seed not in chosen or (only is not None and run.label not in only):
            continue
        if run_status(root / run.name, spec["steps"]) != "pending" or (root / run.name / "metrics.jsonl").exists():
            continue
        match = finished.get(json.dumps(saved_config(run_config(spec, run)), sort_keys=True))
        if match is None:
            continue
        (root / run.name).mkdir(parents=True, exist_ok=True)
        for name in ("config.json", "metrics.jsonl"):
            shutil.copyfile(other / match["folder"] / name, root / run.name / name)
        write_json_atomic(root / run.name / "shared.json", {"shared_from": f"{index['name']}/{match['name']}",
                                                            "result": match.get("result")})
        shared.append(run.name)
    return shared


def _finished_result(folder: Path) -> dict:
    """What `_train_one` returned for a finished run, read back from its last checkpoint."""
    from hvc_core.runs.checkpoint import latest_checkpoint, read_counters
    path, data = latest_checkpoint(folder)
    c = read_counters(data["counters"])
    return {"checkpoint": str(path), **{k: c[k] for k in ("env_steps", "episodes", "learner_steps", "updates",
                                                          "wall_seconds") if k in c}}


def _shared(folder: Path) -> dict | None:
    p = folder / "shared.json"
    return read_json(p, "shared-run note") if p.is_file() and (folder / "metrics.jsonl").is_file() else None


def _train_one(spec: dict, run: SweepRun, folder: str) -> dict:
    """One run to its end (resumed if it has checkpoints), serial inside its own process."""
    import torch
    from hvc_core.highlevel.trainer import HLTrainer
    torch.set_num_threads(1)
    resume = run_status(Path(folder), spec["steps"]) == "started"
    tr = HLTrainer(run_config(spec, run), folder, resume=resume, serial=True, progress=False)
    try:
        return tr.train()
    finally:
        tr.close()


def override(spec: dict, seeds: list[int] | None = None, steps: int | None = None) -> dict:
    """The spec with a subset of its seeds and/or another step budget (a partial sweep; the
    index records what was run, and rerunning with the spec's own values continues it)."""
    spec = dict(spec)
    if seeds is not None:
        unknown = sorted(set(seeds) - set(spec["seeds"]))
        if unknown:
            raise SweepError(f"seeds {unknown} are not in the spec's seeds {spec['seeds']}")
        spec["seeds"] = [s for s in spec["seeds"] if s in seeds]
    if steps is not None:
        if steps < 1:
            raise SweepError(f"steps must be a positive integer, got {steps}")
        spec["steps"] = int(steps)
    return spec


def ship_sweep(root: str | Path, dest: str | Path) -> Path:
    """Copy a sweep's index and each run's config and metric log (no checkpoints, no replay,
    no TensorBoard events) to `dest`, the shipped form the Ablations and Compare pages read.

    Shipping into a folder that already holds a shipped form of the same sweep merges: a run
    finished there and not finished in `root` (say seed 0 of an earlier session, whose run
    folders are gone, before seed 1 is shipped) keeps its files and its index entry."""
    import shutil
    root, dest = Path(root), Path(dest)
    index = read_json(root / "index.json", "sweep index")
    kept = {}
    if (dest / "index.json").is_file():
        before = read_json(dest / "index.json", "shipped sweep index")
        if before.get("name") != index["name"]:
            raise SweepError(f"{dest}: holds the shipped sweep {before.get('name')!r}, not {index['name']!r}")
        kept = {r["name"]: r for r in before["runs"]
                if r["status"] == "finished" and (dest / r["folder"] / "metrics.jsonl").is_file()}
    dest.mkdir(parents=True, exist_ok=True)
    runs = []
    for r in index["runs"]:
        if r["status"] != "finished" and r["name"] in kept:
            runs.append(kept[r["name"]])
            continue
        runs.append(r)
        src = root / r["folder"]
        if not (src / "metrics.jsonl").is_file():
            continue
        (dest / r["folder"]).mkdir(exist_ok=True)
        for name in ("config.json", "metrics.jsonl"):
            if (src / name).is_file():
                shutil.copyfile(src / name, dest / r["folder"] / name)
    seeds_run = sorted({r["seed"] for r in runs if r["status"] == "finished"})
    write_json_atomic(dest / "index.json", {**index, "seeds_run": seeds_run, "runs": runs})
    return dest


def sweep(spec_path: str | Path, out: str | Path | None = None, parallel: int | None = None,
          ray_address: str | None = None, serial: bool = False, progress: bool = True,
          seeds: list[int] | None = None, steps: int | None = None, only: list[str] | None = None,
          share_from: str | Path | None = None) -> dict:
    """Run (or continue) a sweep (optionally only some of its seeds, only the grid points of
    some labels, or another budget, see `override`); returns its index, which lists every
    run of the spec with its status."""
    spec = override(load_spec(spec_path), None, steps)  # the index lists every seed's runs
    chosen = set(override(spec, seeds)["seeds"])
    root = Path(out) if out is not None else Path("runs") / "sweeps" / spec["name"]
    root.mkdir(parents=True, exist_ok=True)
    runs = expand(spec)
    labels = list(dict.fromkeys(r.label for r in runs))
    if only is not None:
        unknown = [x for x in only if x not in labels]
        if unknown:
            raise SweepError(f"labels {unknown} are not in the sweep's grid (its labels: {', '.join(labels)})")
    if share_from is not None:
        share_runs(spec, root, share_from, chosen, only)
    index_path = root / "index.json"
    before = {r["name"]: r for r in read_json(index_path, "sweep index")["runs"]} if index_path.is_file() else {}
    index = {"name": spec["name"], "spec": spec, "seeds_run": sorted(chosen), "runs": []}
    for r in runs:
        folder = root / r.name
        entry = {"name": r.name, "folder": r.name, "label": r.label, "seed": r.seed,
                 "params": r.params, "status": run_status(folder, spec["steps"])}
        if entry["status"] == "finished":  # rerun of a finished run: its recorded result, else its checkpoint's
            entry["result"] = before.get(r.name, {}).get("result") or _finished_result(folder)
        note = _shared(folder) if entry["status"] == "pending" else None
        if note is not None:  # another sweep's run of the same config: finished, not retrained
            entry.update(status="finished", shared_from=note["shared_from"])
            if note.get("result"):
                entry["result"] = note["result"]
        index["runs"].append(entry)
    write_json_atomic(index_path, index)
    todo = [(i, r) for i, r in enumerate(runs) if index["runs"][i]["status"] != "finished" and r.seed in chosen
            and (only is None or r.label in only)]

    def mark(i, status, result=None):
        index["runs"][i]["status"] = status
        if result is not None:
            index["runs"][i]["result"] = {k: v for k, v in result.items() if isinstance(v, (int, float, str, bool))}
        write_json_atomic(index_path, index)

    if serial or not todo:
        for i, r in todo:
            mark(i, "running")
            try:
                mark(i, "finished", _train_one(spec, r, str(root / r.name)))
            except Exception as e:  # one failed run does not stop the sweep; the index says why
                mark(i, "failed", {"error": f"{type(e).__name__}: {e}"})
        return read_json(index_path, "sweep index")
    from hvc_core.training.system import init_ray
    ray = init_ray(ray_address)
    remote = ray.remote(num_cpus=1)(_train_one)
    pending = {}
    queue = list(todo)
    limit = parallel or max(1, int(ray.available_resources().get("CPU", 1)))
    while queue or pending:
        while queue and len(pending) < limit:
            i, r = queue.pop(0)
            pending[remote.remote(spec, r, str(root / r.name))] = i
            mark(i, "running")
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            i = pending.pop(ref)
            try:
                mark(i, "finished", ray.get(ref))
            except Exception as e:
                mark(i, "failed", {"error": f"{type(e).__name__}: {str(e)[:300]}"})
    return read_json(index_path, "sweep index")
