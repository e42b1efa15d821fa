"""Comparison and ablation curves from sweep folders: mean ± standard error over seeds on a
common grid, and final performance as IQM with rliable's stratified bootstrap CIs."""
from __future__ import annotations

import json

import numpy as np

from analyses.comparison import curves, final_scores, iqm_table, run_rows, run_table, sweep_groups


def _fake_sweep(root, finals):
    runs = []
    for label, values in finals.items():
        for seed, v in enumerate(values):
            d = root / f"{label}-seed{seed}"
            d.mkdir(parents=True)
            rows = [{"learner_steps": s, "env_steps": s // 4, "episode_return": v * s / 1000} for s in (0, 500, 1000)]
            (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
            runs.append({"name": d.name, "folder": d.name, "label": label, "seed": seed, "status": "finished"})
    (root / "index.json").write_text(json.dumps({"name": "fake", "runs": runs}))


def test_curves_mean_and_standard_error(tmp_path):
    _fake_sweep(tmp_path, {"a": [1.0, 2.0, 3.0], "b": [10.0, 10.0]})
    g = sweep_groups(tmp_path)
    assert sorted(g) == ["a", "b"] and len(g["a"]) == 3
    c = curves(g, points=3)
    end = c[(c.group == "a") & (c.learner_steps == 1000)].iloc[0]
    assert abs(end["mean"] - 2.0) < 1e-9 and abs(end["se"] - np.std([1, 2, 3], ddof=1) / np.sqrt(3)) < 1e-9
    mid = c[(c.group == "b") & (c.learner_steps == 500)].iloc[0]
    assert abs(mid["mean"] - 5.0) < 1e-9 and mid["se"] == 0.0


def test_iqm_with_bootstrap_ci(tmp_path):
    _fake_sweep(tmp_path, {"a": [1.0, 2.0, 3.0, 4.0, 100.0], "b": [5.0]})
    s = final_scores(sweep_groups(tmp_path), last=1)
    assert np.allclose(sorted(s["a"]), [1, 2, 3, 4, 100])
    t = iqm_table(s, reps=500)
    a = t[t.group == "a"].iloc[0]
    # the IQM of 5 values (rliable: scipy's 25 % trimmed mean) drops the outlier's pull
    from scipy.stats import trim_mean
    assert abs(a["iqm"] - trim_mean([1, 2, 3, 4, 100], 0.25)) < 1e-9 and a["iqm"] < 10
    assert a["ci95_low"] <= a["iqm"] <= a["ci95_high"] and a["ci95_low"] >= 1.0
    again = iqm_table(s, reps=500)
    assert again.equals(t)  # seeded
    assert t[t.group == "b"].iloc[0][["iqm", "ci95_low", "ci95_high"]].tolist() == [5.0, 5.0, 5.0]


def test_run_rows_read_each_runs_end(tmp_path):
    _fake_sweep(tmp_path, {"a": [1.0, 2.0], "b": [10.0]})
    idx = json.loads((tmp_path / "index.json").read_text())
    idx["runs"][0]["result"] = {"wall_seconds": 61.5}
    idx["runs"].append({"name": "b-seed1", "folder": "b-seed1", "label": "b", "seed": 1, "status": "pending"})
    (tmp_path / "index.json").write_text(json.dumps(idx))
    rows = {r["run"]: r for r in run_rows(tmp_path, last=2)}
    assert sorted(rows) == ["a-seed0", "a-seed1", "b-seed0"]  # the pending run has no log
    a1 = rows["a-seed1"]  # returns 0, 1, 2 over learner steps 0, 500, 1000: the last two average 1.5
    assert a1["final"] == 1.5 and a1["env_steps"] == 250 and a1["learner_steps"] == 1000 and a1["group"] == "a"
    assert rows["a-seed0"]["wall_seconds"] == 61.5 and a1["wall_seconds"] is None
    # without a recorded result, the wall time of the log's last row (train-hl writes it on every row)
    log = tmp_path / "a-seed1" / "metrics.jsonl"
    log.write_text(log.read_text() + json.dumps({"learner_steps": 1200, "env_steps": 300, "episode_return": 2.0,
                                                 "wall_seconds": 42.0}) + "\n")
    assert {r["run"]: r for r in run_rows(tmp_path)}["a-seed1"]["wall_seconds"] == 42.0


def test_run_table_lists_every_indexed_run_pending_ones_blank(tmp_path):
    _fake_sweep(tmp_path, {"a": [1.0, 2.0]})
    idx = json.loads((tmp_path / "index.json").read_text())
    idx["runs"][0].update(result={"wall_seconds": 90.0}, shared_from="other/a-seed0")
    idx["runs"].append({"name": "a-seed2", "folder": "a-seed2", "label": "a", "seed": 2, "status": "pending"})
    (tmp_path / "index.json").write_text(json.dumps(idx))
    t = run_table(tmp_path, last=1)
    assert list(t["seed"]) == [0, 1, 2] and list(t["status"]) == ["finished", "finished", "pending"]
    assert t["final"].iloc[1] == 2.0 and np.isnan(t["final"].iloc[2])  # seed 1's last window: 2.0 · 1000 / 1000
    assert t["wall_minutes"].iloc[0] == 1.5 and t["shared_from"].iloc[0] == "other/a-seed0"
