import csv

import numpy as np
import pytest

from hvc_core.mocap.bvh import BvhError, parse_bvh
from tests.conftest import mocap_files
from tests.synthetic import TWO_JOINT


def test_every_shared_clip_parses_with_manifest_frame_counts(mocap_dir):
    with open(mocap_dir / "MANIFEST.csv", newline="") as f:
        manifest = {r["id"]: r for r in csv.DictReader(f)}
    for path in mocap_files():
        b = parse_bvh(path)
        assert len(b.joints) == 31
        assert b.motion.shape == (int(manifest[path.stem]["frames"]), 96)
        assert b.frame_time == pytest.approx(float(manifest[path.stem]["frame_time_s"]))
        assert b.joints[0].channels == ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
        assert np.isfinite(b.motion).all()
        pos = b.forward_kinematics()
        assert pos.shape == (b.num_frames, 31, 3)
        # Standing hip height in these files is 15–19 units (README of the clips).
        assert 10 < np.median(pos[:, 0, 1]) < 22


def test_crlf_and_lf_parse_identically(tmp_path):
    lf, crlf = tmp_path / "lf.bvh", tmp_path / "crlf.bvh"
    lf.write_bytes(TWO_JOINT.encode())
    crlf.write_bytes(TWO_JOINT.replace("\n", "\r\n").encode())
    a, b = parse_bvh(lf), parse_bvh(crlf)
    assert np.array_equal(a.motion, b.motion) and a.names == b.names


def test_hierarchy_channels_and_end_sites(tmp_path):
    p = tmp_path / "s.bvh"
    p.write_text(TWO_JOINT)
    b = parse_bvh(p)
    assert b.names == ["Base", "Arm", "Hand"]
    assert [j.parent for j in b.joints] == [-1, 0, 1]
    assert [j.channel_start for j in b.joints] == [0, 6, 9]
    assert b.joints[1].channels == ("Xrotation", "Yrotation", "Zrotation")
    assert np.array_equal(b.joints[2].end_site, [1, 0, 0])
    assert b.frame_time == 0.5


def test_forward_kinematics_known_values(tmp_path):
    p = tmp_path / "s.bvh"
    p.write_text(TWO_JOINT)
    pos = parse_bvh(p).forward_kinematics()
    # Frame 0: root translated by x=1; Arm at +2y; Hand has position channels (0, 1, 0).
    assert np.allclose(pos[0], [[1, 0, 0], [1, 2, 0], [1, 3, 0]])
    # Frame 1: root rotated +90° about Z maps +y to −x.
    assert np.allclose(pos[1], [[0, 0, 0], [-2, 0, 0], [-3, 0, 0]])


def test_position_channels_override_scaled_offsets(tmp_path):
    p = tmp_path / "s.bvh"
    p.write_text(TWO_JOINT)
    b = parse_bvh(p)
    offsets = np.array([[0, 0, 0], [0, 4, 0], [0, 9, 0]], float)
    pos = b.forward_kinematics(offsets)
    assert np.allclose(pos[0, 1], [1, 4, 0])  # Arm offset replaced
    assert np.allclose(pos[0, 2], [1, 5, 0])  # Hand keeps its position channels


@pytest.mark.parametrize("mutate, line, words", [
    (lambda t: t[: t.index("0 0 0 90")], 25, "truncated"),
    (lambda t: t.replace("0 0 0 90 0 0 0 0 0 0 1 0 0 0 0", "0 0 0 90 0 0 0 0 0 0 1 0 0 0"), 25, "expected 15 numbers, got 14"),
    (lambda t: t.replace("0 0 0 90 0 0", "0 0 0 abc 0 0"), 25, "expected a number, got 'abc'"),
    (lambda t: t.replace("0 0 0 90 0 0", "0 0 0 nan 0 0"), 25, "NaN"),
    (lambda t: t.replace("OFFSET 0 2 0", "OFFSET 0 2"), 8, "OFFSET of 'Arm': expected 3 numbers"),
    (lambda t: t.replace("Frames: 2", "Frames: two"), 22, "Frames:"),
    (lambda t: t.replace("CHANNELS 3 Xrotation", "CHANNELS 3 Wrotation"), 9, "channel names"),
])
def test_bad_input_names_file_line_and_expectation(tmp_path, mutate, line, words):
    p = tmp_path / "bad.bvh"
    p.write_text(mutate(TWO_JOINT))
    with pytest.raises(BvhError) as e:
        parse_bvh(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}:{line}:"), msg
    assert words in msg
    assert "\n" not in msg


def test_missing_file(tmp_path):
    with pytest.raises(BvhError, match="file not found"):
        parse_bvh(tmp_path / "nope.bvh")
