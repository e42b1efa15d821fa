"""Counts and lengths a fragment library or a clip library declares are checked against what
the file holds; a file that disagrees with itself is one clear error."""
import json
import shutil

import h5py
import pytest

from hvc_core.cli import main
from hvc_core.mocap.clip_library import DEFAULT_LIBRARY
from hvc_core.skills.fragments import load_fragments

SHIPPED_FRAGMENTS = "hvc_core/data/fragments.json"


def _break(lib: dict, how: str) -> dict:
    if how == "length":
        lib["length"] = 4  # the fragments are of 3 steps
    elif how == "key_size":
        lib["fragments"][5]["start_key"] = lib["fragments"][5]["start_key"][:-1]
    elif how == "skill_count":
        lib["skills"][0]["fragments"] += 1000000
    elif how == "duplicate":
        lib["duplicate"] = 3
    elif how == "undeclared":
        lib["skills"] = lib["skills"][1:]
        lib["duplicate"] = 1
    elif how == "not_a_number":
        lib["length"] = "3"
    return lib


@pytest.mark.parametrize("how, words", [("length", "declared length 4"), ("key_size", "keys of 18 numbers"),
                                        ("skill_count", "declares 1000028 fragments"),
                                        ("duplicate", "× 3 copies, the file holds 28"),
                                        ("undeclared", "not declared in 'skills'"),
                                        ("not_a_number", "'length' is '3'")])
def test_a_fragment_library_must_hold_what_it_declares(tmp_path, capsys, how, words):
    good = json.loads(open(SHIPPED_FRAGMENTS).read())
    assert load_fragments(SHIPPED_FRAGMENTS)["length"] == 3
    bad = tmp_path / "frags.json"
    bad.write_text(json.dumps(_break(good, how)))
    assert main(["fragments", "list", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"hvc: error: {bad}: ") and words in err[0], err


def test_a_clip_library_whose_fields_disagree_on_the_frame_count_is_refused(tmp_path, capsys):
    lib = tmp_path / "clips.h5"
    shutil.copy(DEFAULT_LIBRARY, lib)
    assert main(["mocap", "list", "--library", str(lib)]) == 0
    with h5py.File(lib, "r+") as f:
        g = f["clips/09_04"]
        short = g["qvel"][()][:-5]
        del g["qvel"]
        g.create_dataset("qvel", data=short)
    capsys.readouterr()
    assert main(["mocap", "list", "--library", str(lib)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "clip '09_04' has 22 poses" in err[0] and "'qvel': 17" in err[0], err


CORE = ["stand", "run", "left_turn", "right_turn"]
JUMPS = [f"jump_{c}{m}" for c in ("13_11", "13_32", "16_06", "16_07") for m in ("", "_mirror")]
TASK_LIBRARIES = {  # the paper's Table 2 and the behaviour ablation, as shipped
    "hvc_core/data/fragments.json": CORE,
    "hvc_core/data/fragments/forage.json": CORE + ["walk_turn_16_27", "walk_turn_16_20"],
    "hvc_core/data/fragments/heterogeneous_forage.json":
        CORE + ["turn_left_16_51", "turn_right_16_53", "about_face_91_53", "about_face_91_53_mirror"],
    "hvc_core/data/fragments/gaps.json": CORE + JUMPS,
    "hvc_core/data/fragments/redundant.json":
        CORE + ["turn_left_16_51", "turn_right_16_53", "walk_turn_16_27", "walk_turn_16_20"],
    "hvc_core/data/fragments/extraneous.json":
        CORE + ["jump_16_07", "jump_16_07_mirror", "about_face_91_53", "about_face_91_53_mirror"],
}


@pytest.mark.parametrize("path", sorted(TASK_LIBRARIES))
def test_the_shipped_task_libraries_cut_their_zoo_skills(path):
    """Each task library holds its skills, in order, each cut from the shipped zoo skill of
    that name along the clip that skill tracks, in 3-step fragments from frame 0."""
    from hvc_core.skills.build import load_policy
    lib = load_fragments(path)
    assert [s["skill"] for s in lib["skills"]] == TASK_LIBRARIES[path]
    assert lib["length"] == 3 and lib["duplicate"] == 1
    for s in lib["skills"]:
        assert s["checkpoint"] == f"hvc_core/data/skills/{s['skill']}.pt"
        assert load_policy(s["checkpoint"])[1]["clip"] == s["clip"]
        frags = [f for f in lib["fragments"] if f["skill"] == s["skill"]]
        assert len(frags) == s["fragments"] > 0
        assert [f["start_frame"] for f in frags] == [3 * i for i in range(len(frags))]
        assert all(f["clip"] == s["clip"] for f in frags)
    assert [f["id"] for f in lib["fragments"]] == list(range(len(lib["fragments"])))
