"""Sweeps: spec checking, the grid × seeds expansion, and rerunning a sweep skips finished
runs and resumes unfinished ones."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from analyses.sweep import SweepError, expand, load_spec, override, run_status, ship_sweep, sweep

SPEC = """name: tiny
task: go_to_target
controller: fragments
steps: {steps}
seeds: [0, 1]
grid:
  fragments: [hvc_core/data/fragments/core_len3.json, hvc_core/data/fragments/core_len10.json]
labels:
  fragments: {{hvc_core/data/fragments/core_len3.json: len3, hvc_core/data/fragments/core_len10.json: len10}}
set: {{log_every: 100, checkpoint_every: 150, min_replay: 4}}
"""


def test_shipped_specs_load_and_expand():
    specs = sorted(Path("analyses/sweeps").glob("*.yaml"))
    assert {p.stem for p in specs} >= {"fragment_length", "fragment_count", "redundant_extraneous",
                                       "approaches_go_to_target"}
    counts = {p.stem: len(expand(load_spec(p))) for p in specs}
    assert counts["fragment_length"] == 12 and counts["fragment_count"] == 9 and counts["approaches_go_to_target"] == 9
    runs = expand(load_spec("analyses/sweeps/approaches_go_to_target.yaml"))
    assert sorted({r.params["controller"] for r in runs}) == ["fragments", "steerable", "switching"]
    assert sorted({r.seed for r in runs}) == [0, 1, 2]


@pytest.mark.parametrize("bad, message", [
    ("name: x\ntask: jump\ncontroller: fragments\nsteps: 10\nseeds: [0]\n", "field 'task'"),
    ("name: x\ntask: walls\ncontroller: fragments\nsteps: 10\nseeds: [0]\ngrid: {lr: 3}\n", "non-empty list"),
    ("name: x\ntask: walls\ncontroller: fragments\nsteps: 10\nseeds: [0]\ngrid: {speed: [1]}\n", "not a train-hl config"),
    ("name: x\ntask: walls\ncontroller: fragments\nseeds: [0]\n", "missing field 'steps'"),
    ("name: x\ntask: walls\ncontroller: fragments\nsteps: 10\nseeds: [0]\ncolour: red\n", "unknown fields"),
])
def test_bad_specs_name_the_field(tmp_path, bad, message):
    p = tmp_path / "s.yaml"
    p.write_text(bad)
    with pytest.raises(SweepError, match=message):
        load_spec(p)


def test_rerun_skips_finished_and_resumes_unfinished(tmp_path):
    spec = tmp_path / "s.yaml"
    spec.write_text(SPEC.format(steps=200))
    out = tmp_path / "sw"
    index = sweep(spec, out=out, serial=True, progress=False)
    assert [r["status"] for r in index["runs"]] == ["finished"] * 4
    assert {r["name"] for r in index["runs"]} == {"len3-seed0", "len3-seed1", "len10-seed0", "len10-seed1"}
    cfg = json.loads((out / "len10-seed1" / "config.json").read_text())
    assert cfg["fragments"].endswith("core_len10.json") and cfg["seed"] == 1 and cfg["steps"] == 200
    mtimes = {r["name"]: (out / r["name"] / "metrics.jsonl").stat().st_mtime_ns for r in index["runs"]}
    wall = {r["name"]: r["result"]["wall_seconds"] for r in index["runs"]}
    again = sweep(spec, out=out, serial=True, progress=False)  # nothing to do
    assert all((out / n / "metrics.jsonl").stat().st_mtime_ns == t for n, t in mtimes.items())
    assert {r["name"]: r["result"]["wall_seconds"] for r in again["runs"]} == pytest.approx(wall, rel=1e-6)  # kept
    assert [r["status"] for r in again["runs"]] == ["finished"] * 4
    spec.write_text(SPEC.format(steps=400))  # a bigger budget: every run is resumed, not restarted
    assert run_status(out / "len3-seed0", 400) == "started"
    more = sweep(spec, out=out, serial=True, progress=False)
    assert [r["status"] for r in more["runs"]] == ["finished"] * 4
    rows = [json.loads(line) for line in (out / "len3-seed0" / "metrics.jsonl").read_text().splitlines()]
    steps = [r["env_steps"] for r in rows]
    assert steps == sorted(steps) and steps[-1] >= 400 and steps[0] < 200  # one curve, continued


def test_cli_bad_spec_is_one_line(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("name: [unclosed\n")
    r = subprocess.run([sys.executable, "-m", "hvc_core", "sweep", str(p)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not valid YAML" in r.stderr and r.stderr.count("\n") == 1


def test_partial_sweep_then_shipped_form(tmp_path):
    spec = tmp_path / "s.yaml"
    spec.write_text(SPEC.format(steps=400))
    with pytest.raises(SweepError, match=r"seeds \[7\]"):
        override(load_spec(spec), seeds=[7])
    out = tmp_path / "sw"
    index = sweep(spec, out=out, serial=True, progress=False, seeds=[1], steps=150)
    status = {r["name"]: r["status"] for r in index["runs"]}  # every seed listed, only seed 1 run
    assert status == {"len3-seed0": "pending", "len3-seed1": "finished", "len10-seed0": "pending",
                      "len10-seed1": "finished"}
    assert index["spec"]["steps"] == 150 and index["seeds_run"] == [1]
    assert not (out / "len3-seed0").exists()
    again = sweep(spec, out=out, serial=True, progress=False, seeds=[0], steps=150)  # seed 1 stays listed
    assert all(r["status"] == "finished" for r in again["runs"])
    shipped = ship_sweep(out, tmp_path / "shipped")
    for r in again["runs"]:
        assert sorted(p.name for p in (shipped / r["folder"]).iterdir()) == ["config.json", "metrics.jsonl"]
        assert (shipped / r["folder"] / "metrics.jsonl").read_bytes() == (out / r["folder"] / "metrics.jsonl").read_bytes()
    assert json.loads((shipped / "index.json").read_text())["runs"] == again["runs"]


def test_only_some_labels_and_shipping_merges_into_an_earlier_shipped_form(tmp_path):
    spec = tmp_path / "s.yaml"
    spec.write_text(SPEC.format(steps=150))
    with pytest.raises(SweepError, match=r"labels \['len7'\]"):
        sweep(spec, out=tmp_path / "bad", serial=True, progress=False, only=["len7"])
    first = tmp_path / "session1"  # one session: seed 0 of len10 only, shipped
    index = sweep(spec, out=first, serial=True, progress=False, seeds=[0], only=["len10"])
    assert {r["name"]: r["status"] for r in index["runs"]} == {
        "len3-seed0": "pending", "len3-seed1": "pending", "len10-seed0": "finished", "len10-seed1": "pending"}
    shipped = ship_sweep(first, tmp_path / "shipped")
    curve = (shipped / "len10-seed0" / "metrics.jsonl").read_bytes()
    second = tmp_path / "session2"  # a later session without the first's run folders: seed 1
    sweep(spec, out=second, serial=True, progress=False, seeds=[1])
    merged = json.loads((ship_sweep(second, shipped) / "index.json").read_text())
    status = {r["name"]: r["status"] for r in merged["runs"]}
    assert status == {"len3-seed0": "pending", "len3-seed1": "finished", "len10-seed0": "finished",
                      "len10-seed1": "finished"}
    assert merged["seeds_run"] == [0, 1]
    assert (shipped / "len10-seed0" / "metrics.jsonl").read_bytes() == curve  # kept, not lost
    assert (shipped / "len3-seed1" / "metrics.jsonl").read_bytes() == (second / "len3-seed1" / "metrics.jsonl").read_bytes()
    other = tmp_path / "other.yaml"
    other.write_text(SPEC.format(steps=150).replace("name: tiny", "name: another"))
    sweep(other, out=tmp_path / "o", serial=True, progress=False, seeds=[0], only=["len3"])
    with pytest.raises(SweepError, match="holds the shipped sweep 'tiny'"):
        ship_sweep(tmp_path / "o", shipped)


def test_a_run_of_the_same_config_is_shared_from_another_sweep_not_retrained(tmp_path):
    from analyses.sweep import share_runs
    a = tmp_path / "a.yaml"
    a.write_text(SPEC.format(steps=150))
    sweep(a, out=tmp_path / "A", serial=True, progress=False, seeds=[0], only=["len3"])
    b = tmp_path / "b.yaml"  # another sweep whose dup1 point is the same run as a's len3
    b.write_text(SPEC.format(steps=150).replace("name: tiny", "name: count").replace(
        "core_len10.json: len10", "core_len3_dup2.json: dup2").replace(
        "core_len10.json]", "core_len3_dup2.json]").replace("core_len3.json: len3", "core_len3.json: dup1"))
    index = sweep(b, out=tmp_path / "B", serial=True, progress=False, seeds=[0], only=["dup1"], share_from=tmp_path / "A")
    entry = {r["name"]: r for r in index["runs"]}["dup1-seed0"]
    assert entry["status"] == "finished" and entry["shared_from"] == "tiny/len3-seed0"
    assert not (tmp_path / "B" / "dup1-seed0" / "checkpoints").exists()  # taken over, not trained
    assert ((tmp_path / "B" / "dup1-seed0" / "metrics.jsonl").read_bytes()
            == (tmp_path / "A" / "len3-seed0" / "metrics.jsonl").read_bytes())
    again = sweep(b, out=tmp_path / "B", serial=True, progress=False, seeds=[0], only=["dup1"])
    assert {r["name"]: r for r in again["runs"]}["dup1-seed0"]["status"] == "finished"  # stays shared
    shipped = json.loads((ship_sweep(tmp_path / "B", tmp_path / "shipped") / "index.json").read_text())
    assert {r["name"]: r.get("shared_from") for r in shipped["runs"]}["dup1-seed0"] == "tiny/len3-seed0"
    c = tmp_path / "c.yaml"  # a different learning rate is a different run: nothing shared
    c.write_text(SPEC.format(steps=150).replace("min_replay: 4}", "min_replay: 4, lr: 0.003}"))
    assert share_runs(load_spec(c), tmp_path / "C", tmp_path / "A", {0}, None) == []
