"""analyses/switches.py and `hvc analyse switch|switches`: a within-clip continuation of the
run clip survives and is deterministic, a switch that falls is reported as a fall, the
start state is the reference state of the source fragment's clip frame, the survival matrix
over the shipped library's skill pairs (diagonal = within-clip continuations, off-diagonal
dest = the nearest start key), and the CLI's one-line error for a fragment id out of range."""
from __future__ import annotations

import json

import numpy as np
import pytest

from analyses import switches as W
from hvc_core.highlevel.controllers import DEFAULT_FRAGMENTS
from hvc_core.skills.fragments import load_fragments

LIB = load_fragments(DEFAULT_FRAGMENTS)
FRAGS = LIB["fragments"]


def _first(skill: str, index: int = 0) -> int:
    return next(p for p, f in enumerate(FRAGS) if f["skill"] == skill and f["index"] == index)


@pytest.fixture(scope="module")
def ctrl():
    c = W.switch_env(DEFAULT_FRAGMENTS)
    yield c
    c.env.close()


def test_within_run_clip_survives_and_is_deterministic(ctrl):
    src = _first("run", 2)
    dst = W.next_fragment(LIB, src)
    assert FRAGS[dst]["skill"] == "run" and FRAGS[dst]["index"] == 3
    a = W.simulate_switch(DEFAULT_FRAGMENTS, src, dst, follow=30, seed=0)
    assert a["steps"] == 30 and not a["fell"] and a["ended"] == "follow"
    assert len(a["root_height"]) == 1 + FRAGS[src]["length"] + 30 and min(a["root_height"]) > 0.6
    assert (a["source_skill"], a["dest_skill"], a["source_clip"]) == ("run", "run", "09_04")
    b = W.simulate_switch(DEFAULT_FRAGMENTS, src, dst, follow=30, seed=0)
    assert a["root_height"] == b["root_height"] and {k: v for k, v in a.items() if "initial" not in k} == \
        {k: v for k, v in b.items() if "initial" not in k}
    c = W.run_switch(ctrl, src, dst, follow=30, seed=0)  # a used controller gives the same (no carried state)
    assert c["root_height"] == a["root_height"]
    # the run clip is cyclic: its last fragment continues with its first
    last = max((p for p, f in enumerate(FRAGS) if f["skill"] == "run"), key=lambda p: FRAGS[p]["index"])
    assert W.next_fragment(LIB, last) == _first("run", 0)
    # a non-cyclic clip ends
    stand_last = max((p for p, f in enumerate(FRAGS) if f["skill"] == "stand"), key=lambda p: FRAGS[p]["index"])
    assert W.next_fragment(LIB, stand_last) is None


def test_a_fall_is_reported(ctrl):
    """right_turn's last fragment → stand's first falls well within 30 steps (shipped skills)."""
    r = W.run_switch(ctrl, _first("right_turn", 10), _first("stand", 0), follow=30, seed=0)
    assert r["fell"] and r["ended"] == "fell" and 0 < r["steps"] < 30
    assert len(r["root_height"]) == 1 + 3 + r["steps"] and r["root_height"][-1] < 0.5
    frames = W.run_switch(ctrl, _first("run", 0), _first("run", 1), follow=3, seed=0, frames=True)["frames"]
    assert len(frames) == 1 + 3 + 3 and frames[0].shape == (192, 192, 3) and frames[0].std() > 5


@pytest.mark.parametrize("skill,index", [("left_turn", 4), ("run", 5)])
def test_start_state_is_the_reference_state_of_the_source_frame(ctrl, skill, index):
    from scipy.spatial.transform import Rotation
    from hvc_core.mocap.clip import ReferencePoser
    from hvc_core.mocap.clip_library import DEFAULT_LIBRARY, load_library
    from hvc_core.sim.humanoid import CONTROL_TIMESTEP, floor_model
    from hvc_core.tasks.starts import UPRIGHT_QUAT, heading
    src = _first(skill, index)
    f = FRAGS[src]
    raw = load_library(DEFAULT_LIBRARY)[f["clip"]]
    clip = raw.resampled(1.0 / CONTROL_TIMESTEP, ReferencePoser(floor_model()))  # the control rate, as the skill
    k = f["start_frame"]
    r = W.run_switch(ctrl, src, W.next_fragment(LIB, src), follow=1, seed=3)
    q, v, h = r["initial_qpos"], r["initial_qvel"], ctrl.env.sim.humanoid
    np.testing.assert_array_equal(q[h.joint_qpos], clip.qpos[k, 7:])  # joints exactly
    np.testing.assert_array_equal(v[h.joint_qvel], clip.qvel[k, 6:])
    assert q[h.root_qpos][2] == clip.qpos[k, 2]  # root height exactly
    assert not np.allclose(q[h.joint_qpos], raw.qpos[k, 7:], atol=1e-3)  # not the 30 Hz frame of that number
    np.testing.assert_allclose(q[h.root_qpos][:2], 0.0, atol=0)
    placed, ref = (Rotation.from_quat(np.asarray(x)[[1, 2, 3, 0]]) for x in (q[h.root_qpos][3:7], clip.qpos[k, 3:7]))
    np.testing.assert_allclose(placed.inv().apply([0, 0, 1]), ref.inv().apply([0, 0, 1]), atol=1e-9)  # tilt kept
    up = np.asarray(UPRIGHT_QUAT) / np.linalg.norm(UPRIGHT_QUAT)
    assert heading(q[h.root_qpos][3:7]) == pytest.approx(heading(up), abs=1e-9)  # turned to the spawn heading


def test_switch_survival_matrix_over_skill_pairs():
    r = W.switch_survival(DEFAULT_FRAGMENTS, trials=2, follow=15, seed=0)
    skills = [s["skill"] for s in LIB["skills"]]
    assert r["rows"] == r["cols"] == skills and len(skills) == 4
    for k in ("survival", "completed", "mean_steps", "clip_end"):
        assert np.asarray(r[k]).shape == (4, 4)
    assert np.all((0 <= r["survival"]) & (r["survival"] <= 1)) and np.all(r["mean_steps"] <= 15)
    np.testing.assert_allclose(r["survival"], r["completed"] + r["clip_end"])
    assert len(r["trials"]) == 16 * 2
    mean, std = W.key_scale(LIB)
    keys = np.array([[*f["start_key"], *f["end_key"]] for f in FRAGS])
    assert np.allclose(mean, np.concatenate([keys[:, :18], keys[:, 18:]]).mean(0))
    surv = np.zeros((4, 4))
    for t in r["trials"]:
        a, b = skills.index(t["source_skill"]), skills.index(t["dest_skill"])
        s, d = FRAGS[t["source"]], FRAGS[t["dest"]]
        assert (s["skill"], d["skill"]) == (t["source_skill"], t["dest_skill"])
        if a == b:  # the control: continue in the clip
            assert d["clip"] == s["clip"] and d["index"] == s["index"] + 1
        else:  # nearest start key (standardised) to the source's end key among B's fragments
            cands = [p for p, f in enumerate(FRAGS) if f["skill"] == t["dest_skill"]]
            dist = [np.linalg.norm((np.array(FRAGS[p]["start_key"]) - s["end_key"]) / std) for p in cands]
            assert t["dest"] == cands[int(np.argmin(dist))]
        surv[a, b] += not t["fell"]
    np.testing.assert_allclose(r["survival"], surv / 2)
    assert r["survival"][skills.index("run"), skills.index("run")] == 1.0
    p = r["provenance"]
    assert p["fragments_sha256"] and p["clips_sha256"] and set(p["skills"]) == set(skills)
    assert (p["trials"], p["follow"], p["seed"], p["dest"]) == (2, 15, 0, "nearest")


def test_cli_switch_json_and_out_of_range_error(capsys, tmp_path):
    from hvc_core.cli import main
    assert main(["analyse", "switch", "999", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hvc: error: "), err
    assert "999" in err[0] and "fragments.json" in err[0] and "0–60" in err[0], err
    assert main(["analyse", "switches", "--dest", "far"]) == 2
    assert "--dest far" in capsys.readouterr().err
    src = _first("run", 0)
    assert main(["analyse", "switch", str(src), str(src + 1), "--follow", "6", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["steps"], out["fell"], out["source"], out["dest"]) == (6, False, src, src + 1)
    assert out["provenance"]["fragments"] == "hvc_core/data/fragments.json"


def test_reference_pose_images_join_consecutive_fragments(ctrl):
    """A fragment's end pose is the next fragment's start pose (same reference frame, the
    state only set, never stepped): identical pixels; the images have the requested size."""
    src = _first("run", 2)
    nxt = W.next_fragment(LIB, src)
    assert FRAGS[nxt]["start_frame"] == FRAGS[src]["start_frame"] + FRAGS[src]["length"]
    start, end = W.reference_pose_images(DEFAULT_FRAGMENTS, src, size=96, ctrl=ctrl)
    (nxt_start,) = W.reference_pose_images(DEFAULT_FRAGMENTS, nxt, which=("start",), size=96)  # its own controller
    for img in (start, end, nxt_start):
        assert img.shape == (96, 96, 3) and img.dtype == np.uint8 and img.std() > 5  # not blank
    np.testing.assert_array_equal(end, nxt_start)
    assert np.abs(start.astype(int) - end).mean() > 0.5  # the run clip moves over a fragment
    (big,) = W.reference_pose_images(DEFAULT_FRAGMENTS, src, which="end", ctrl=ctrl)
    assert big.shape == (160, 160, 3)
    # the end frame is clamped to the clip's last frame
    last = max((p for p, f in enumerate(FRAGS) if f["skill"] == "run"), key=lambda p: FRAGS[p]["index"])
    n = ctrl.skills["run"].clip.num_frames
    assert W.fragment_frame(FRAGS[last], "end", n) == min(FRAGS[last]["start_frame"] + FRAGS[last]["length"], n - 1)
    assert W.fragment_frame({"start_frame": n - 2, "length": 5}, "end", n) == n - 1
    with pytest.raises(ValueError, match="which 'middle'"):
        W.reference_pose_images(DEFAULT_FRAGMENTS, src, which=("middle",), ctrl=ctrl)
    with pytest.raises(ValueError, match="0–60"):
        W.reference_pose_images(DEFAULT_FRAGMENTS, 999, ctrl=ctrl)


def test_selected_transition_reads_a_point_selection():
    """What st.altair_chart(on_select="rerun") returns for a click on a heatmap cell (a point
    selection over the fields source and dest) gives (source, dest); nothing picked: None."""
    from streamlit.elements.vega_charts import VegaLiteStateSerde
    serde = VegaLiteStateSerde(["transition"])
    clicked = serde.deserialize('{"selection": {"transition": [{"source": 12, "dest": 40}]}}')
    assert W.selected_transition(clicked) == (12, 40)
    assert W.selected_transition({"selection": {"transition": [{"source": 1, "dest": 2},
                                                                {"source": 3.0, "dest": 4}]}}) == (3, 4)
    assert W.selected_transition(serde.deserialize(None)) is None  # no click yet: {"transition": {}}
    assert W.selected_transition({"selection": {"transition": []}}) is None
    assert W.selected_transition({"selection": {"other": [{"source": 1, "dest": 2}]}}) is None
    assert W.selected_transition({"selection": {"transition": [{"from": "a", "to": "b"}]}}) is None
    assert W.selected_transition(None) is None
