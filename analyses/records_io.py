"""Evaluation records for the analyses: run folders or record files → records, their fragment
library, their agent, and the provenance a figure carries (commit, config hash, checkpoint)."""
from __future__ import annotations

import subprocess
from pathlib import Path

from hvc_core.io import file_sha256

REPO = Path(__file__).resolve().parents[1]


class AnalysisInputError(ValueError):
    """Input an analysis cannot use, phrased for the user (which file, what is wrong)."""


def record_paths(targets: list[str | Path]) -> list[Path]:
    """Record files named by `targets`: a run folder means all of `<run>/episodes/*.h5`, an
    episodes folder its own `episode_*.h5`."""
    from hvc_core.runs.records import list_records
    out: list[Path] = []
    for t in map(Path, targets):
        if t.is_dir():
            found = list_records(t) or sorted(t.glob("episode_*.h5"))
            if not found:
                raise AnalysisInputError(f"{t}: no evaluation records in {t / 'episodes'} "
                                         f"(record some with: hvc eval-hl {t} --record)")
            out += found
        elif t.is_file():
            out.append(t)
        else:
            raise AnalysisInputError(f"{t}: no such run folder or record file")
    if not out:
        raise AnalysisInputError("no evaluation records given")
    return out


def load_records(targets: list[str | Path]) -> list[dict]:
    """The records of `targets`, each with its file path under `"path"`."""
    from hvc_core.runs.records import RecordError, read_record
    recs = []
    for p in record_paths(targets):
        try:
            r = read_record(p)
        except RecordError as e:
            raise AnalysisInputError(str(e)) from None
        r["path"] = str(p)
        recs.append(r)
    return recs


def one_checkpoint(records: list[dict]) -> str:
    """The checkpoint sha256 all records share; a record from another checkpoint is refused."""
    first = records[0]["attrs"].get("checkpoint_sha256", "")
    for r in records[1:]:
        sha = r["attrs"].get("checkpoint_sha256", "")
        if sha != first:
            raise AnalysisInputError(f"{r.get('path', 'a record')}: recorded with checkpoint {sha[:12]}…, "
                                     f"but {records[0].get('path', 'the first record')} with {first[:12]}… "
                                     f"(analyse one checkpoint's records at a time)")
    return first


def _resolve(path: str) -> Path:
    p = Path(path)
    if p.is_file() or p.is_absolute():
        return p
    return REPO / p  # libraries recorded relative to the checkout (the shipped one)


def library_of(record: dict) -> dict:
    """The fragment library a record was made with, checked against its recorded sha256."""
    from hvc_core.skills.fragments import load_fragments
    a = record["attrs"]
    if not a.get("fragments"):
        raise AnalysisInputError(f"{record.get('path', 'record')}: controller {a.get('controller')!r} "
                                 f"records no fragment library")
    p = _resolve(a["fragments"])
    if not p.is_file():
        raise AnalysisInputError(f"{record.get('path', 'record')}: its fragment library {p} is missing")
    if a.get("fragments_sha256") and file_sha256(p) != a["fragments_sha256"]:
        raise AnalysisInputError(f"{p}: sha256 differs from the one recorded in {record.get('path', 'the record')} "
                                 f"(the library changed since)")
    return load_fragments(p)


def checkpoint_of(record: dict) -> Path:
    """The checkpoint file a record was made with, checked against its recorded sha256."""
    a = record["attrs"]
    p = _resolve(str(a.get("checkpoint", "")))
    if not a.get("checkpoint") or not p.is_file():
        raise AnalysisInputError(f"{record.get('path', 'record')}: its checkpoint {a.get('checkpoint')!r} is missing")
    if file_sha256(p) != a.get("checkpoint_sha256"):
        raise AnalysisInputError(f"{p}: sha256 differs from the one recorded in {record.get('path', 'the record')}")
    return p


def agent_of(record: dict):
    """The agent (weights frozen) that produced a record."""
    from hvc_core.highlevel.evaluate import load_agent
    agent, *_ = load_agent(checkpoint_of(record))
    agent.eval()
    return agent


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def provenance(records: list[dict]) -> dict:
    """Where the analysed records come from: commit, and per run its config hash, checkpoint(s),
    seeds and episode count."""
    runs: dict[str, dict] = {}
    for r in records:
        run = Path(r["path"]).resolve().parent.parent
        row = runs.setdefault(str(run), {"run": str(run), "config_sha256": "unknown", "checkpoint_sha256": [],
                                         "seeds": [], "episodes": 0})
        if (run / "config.json").is_file():
            row["config_sha256"] = file_sha256(run / "config.json")
        sha = r["attrs"].get("checkpoint_sha256", "")
        if sha not in row["checkpoint_sha256"]:
            row["checkpoint_sha256"].append(sha)
        row["seeds"].append(int(r["attrs"].get("seed", -1)))
        row["episodes"] += 1
    return {"commit": git_commit(), "episodes": len(records), "runs": list(runs.values())}
