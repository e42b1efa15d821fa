"""A run killed between two checkpoints and resumed draws one curve: the rows written past the
checkpoint are dropped from metrics.jsonl and eval.jsonl and purged from TensorBoard."""
import signal
import subprocess
import sys
import time
from pathlib import Path

from hvc_core.runs.checkpoint import latest_checkpoint, list_checkpoints
from hvc_core.runs.metrics import POSITIONS_KEY, MetricsWriter, ResumePoint, read_metrics, resume_point
from hvc_core.skills.tracker import SkillTrainer
from tests.test_training import _cfg

REPO = Path(__file__).resolve().parents[1]
# A small serial trainer that runs until it is killed: checkpoints every 300 env steps, a
# metrics row every 100.
TRAIN_UNTIL_KILLED = f"""
import sys
sys.path.insert(0, {str(REPO)!r})
from tests.test_training import _cfg
from hvc_core.skills.tracker import SkillTrainer
SkillTrainer(_cfg(steps=10**7), sys.argv[1], serial=True, progress=False).train()
"""


def _ckpt_step(path: Path) -> int:
    return int(path.stem.split("_")[1])


def _kill_between_checkpoints(run: Path) -> None:
    """Start the trainer and SIGKILL it once it has logged learner steps past a checkpoint
    taken after the learner started."""
    proc = subprocess.Popen([sys.executable, "-c", TRAIN_UNTIL_KILLED, str(run)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 240
    try:
        while time.time() < deadline and proc.poll() is None:
            ckpts = [p for p in list_checkpoints(run) if _ckpt_step(p) > 0]
            if ckpts:
                past = [r for r in read_metrics(run / "metrics.jsonl") if r["learner_steps"] > _ckpt_step(ckpts[-1])]
                if len(past) >= 2:
                    proc.send_signal(signal.SIGKILL)
                    break
            time.sleep(0.02)
    finally:
        if proc.poll() is None:
            proc.kill()
        _, err = proc.communicate()
    assert proc.returncode == -signal.SIGKILL, err.decode()[-2000:]


def _strictly_increasing(values) -> bool:
    return all(a < b for a, b in zip(values, values[1:]))


def test_resume_after_sigkill_draws_one_curve(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "run"
    _kill_between_checkpoints(run)
    path, data = latest_checkpoint(run)
    ckpt_steps, ckpt_env = int(data["learner_steps"]), int(data["counters"]["env_steps"])
    killed_rows = read_metrics(run / "metrics.jsonl")
    assert any(r["learner_steps"] > ckpt_steps for r in killed_rows)  # rows the resume will write again
    assert len(killed_rows) > data[POSITIONS_KEY]["metrics"]["rows"]
    tr = SkillTrainer(_cfg(steps=ckpt_env + 600), run, resume=True, serial=True, progress=False)
    try:
        tr.train()
    finally:
        tr.close()
    rows = read_metrics(run / "metrics.jsonl")
    assert rows[:data[POSITIONS_KEY]["metrics"]["rows"]] == killed_rows[:data[POSITIONS_KEY]["metrics"]["rows"]]
    curve = [r for r in rows if "reward_mean" in r]  # what the Runs page draws against learner steps
    steps = [r["learner_steps"] for r in curve]
    after = [s for s in steps if s > 0]
    assert _strictly_increasing(after) and steps == sorted(steps), steps
    assert max(steps) > ckpt_steps
    assert _strictly_increasing([r["env_steps"] for r in curve])
    evals = read_metrics(run / "eval.jsonl")
    assert _strictly_increasing([r["env_steps"] for r in evals]) and evals[-1]["env_steps"] >= ckpt_env + 600
    assert [r["learner_steps"] for r in evals] == sorted(r["learner_steps"] for r in evals)
    acc = EventAccumulator(str(run / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    tb_steps = [e.step for e in acc.Scalars("metrics/reward_mean")]
    assert tb_steps == sorted(tb_steps) and _strictly_increasing([s for s in tb_steps if s > 0]), tb_steps


def test_cut_back_keeps_rows_to_the_checkpoint(tmp_path):
    """Rows past the resume point go, a torn last line too; a checkpoint from before stored
    positions cuts by its learner step; a start from scratch drops an earlier attempt's rows."""
    w = MetricsWriter(tmp_path, "m", tensorboard=False)
    for s in (0, 100, 200, 300):
        w.write({"learner_steps": s})
    w.close()
    with open(tmp_path / "m.jsonl", "a") as f:
        f.write('{"learner_steps": 4')  # killed mid-line
    w = MetricsWriter(tmp_path, "m", tensorboard=False, resume_at=ResumePoint(learner_steps=300, rows=2))
    w.write({"learner_steps": 300})
    w.close()
    assert [r["learner_steps"] for r in read_metrics(tmp_path / "m.jsonl")] == [0, 100, 300]
    old = resume_point({"learner_steps": 100}, "m")
    assert old == ResumePoint(100, None)
    MetricsWriter(tmp_path, "m", tensorboard=False, resume_at=old).close()
    assert [r["learner_steps"] for r in read_metrics(tmp_path / "m.jsonl")] == [0, 100]
    MetricsWriter(tmp_path, "m", tensorboard=False, resume_at=resume_point(None, "m")).close()
    assert read_metrics(tmp_path / "m.jsonl") == [] and not list(tmp_path.glob(".m*"))
