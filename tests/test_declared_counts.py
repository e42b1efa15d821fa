"""Counts and lengths a fragment library or a clip library declares are checked against what
the file holds; a file that disagrees with itself is one clear error."""
import json
import shutil

import h5py
import numpy as np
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
