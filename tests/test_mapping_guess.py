"""`hvc mocap mapping`: a starting joint mapping guessed from a hierarchy's structure. For the
CMU files it is the built-in mapping; for CMU motion re-exported under other skeletons
(renamed joints, zero-offset joints at the hips, metres, 3ds-Max names and channel order) it
finds the same bodies and the clips fit as the CMU ones do."""
import dataclasses
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hvc_core.cli import main
from hvc_core.mocap.bvh import parse_bvh
from hvc_core.mocap.importer import ClipImporter
from hvc_core.mocap.mapping import CMU_MAPPING, load_mapping
from hvc_core.mocap.mapping_guess import as_mapping, guess_mapping, side_from_name
from tests.conftest import mocap_files

CLIP = "09_04.bvh"  # a run: every limb moves
METRES_PER_UNIT = 0.056444  # the cgspeed files' unit


@dataclasses.dataclass
class J:
    """A joint being rewritten: its motion columns travel with it."""
    name: str
    parent: str | None
    offset: np.ndarray
    channels: tuple[str, ...]
    values: np.ndarray  # (frames, len(channels))
    end_site: np.ndarray | None = None


def _joints(bvh) -> list[J]:
    return [J(j.name, bvh.joints[j.parent].name if j.parent >= 0 else None, j.offset.copy(), j.channels,
              bvh.motion[:, j.channel_start:j.channel_start + len(j.channels)].copy(),
              None if j.end_site is None else j.end_site.copy()) for j in bvh.joints]


def _children(js: list[J], name: str) -> list[J]:
    return [j for j in js if j.parent == name]


def _write(js: list[J], frame_time: float, path) -> None:
    """A BVH file of the joints, depth first from the root, columns in that order."""
    order, lines = [], ["HIERARCHY"]

    def emit(j: J, depth: int) -> None:
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if j.parent is None else 'JOINT'} {j.name}")
        lines.extend([f"{pad}{{", f"{pad}  OFFSET {' '.join(f'{v:.9g}' for v in j.offset)}",
                      f"{pad}  CHANNELS {len(j.channels)} {' '.join(j.channels)}".rstrip()])
        order.append(j)
        for c in _children(js, j.name):
            emit(c, depth + 1)
        if j.end_site is not None:
            lines.extend([f"{pad}  End Site", f"{pad}  {{",
                          f"{pad}    OFFSET {' '.join(f'{v:.9g}' for v in j.end_site)}", f"{pad}  }}"])
        lines.append(f"{pad}}}")

    emit(next(j for j in js if j.parent is None), 0)
    motion = np.concatenate([j.values for j in order], axis=1)
    lines += ["MOTION", f"Frames: {len(motion)}", f"Frame Time: {frame_time:.9g}"]
    lines += [" ".join(f"{v:.9g}" for v in row) for row in motion]
    path.write_text("\n".join(lines) + "\n")


def _insert_below(js: list[J], name: str, new: str) -> None:
    """A zero-offset joint with zero rotations between `name` and its children."""
    for c in _children(js, name):
        c.parent = new
    frames = len(js[0].values)
    js.insert(js.index(next(j for j in js if j.name == name)) + 1,
              J(new, name, np.zeros(3), ("Zrotation", "Yrotation", "Xrotation"), np.zeros((frames, 3))))


def _remove(js: list[J], name: str) -> None:
    """Take out a joint at its parent's place that never rotates: its children keep their offsets."""
    j = next(j for j in js if j.name == name)
    assert not j.offset.any() and not j.values.any(), name
    for c in _children(js, name):
        c.parent = j.parent
    js.remove(j)


def _drop_subtree(js: list[J], name: str) -> None:
    for c in _children(js, name):
        _drop_subtree(js, c.name)
    js.remove(next(j for j in js if j.name == name))


def _in_metres(js: list[J]) -> None:
    for j in js:
        j.offset = j.offset * METRES_PER_UNIT
        if j.end_site is not None:
            j.end_site = j.end_site * METRES_PER_UNIT
        pos = [k for k, c in enumerate(j.channels) if c.endswith("position")]
        j.values[:, pos] *= METRES_PER_UNIT


def _reorder(js: list[J], order: str) -> None:
    """Rotation channels in another Euler order, the same rotations (3ds Max writes ZXY)."""
    for j in js:
        rot = [k for k, c in enumerate(j.channels) if c.endswith("rotation")]
        pos = [k for k, c in enumerate(j.channels) if c.endswith("position")]
        axes = "".join(j.channels[k][0] for k in rot)
        angles = Rotation.from_euler(axes, j.values[:, rot], degrees=True).as_euler(order, degrees=True)
        angles[np.abs(angles) < 1e-9] = 0.0  # a T-pose stays exactly zero
        j.channels = tuple(j.channels[k] for k in pos) + tuple(f"{a}rotation" for a in order)
        j.values = np.concatenate([j.values[:, pos], angles], axis=1)


def renamed_copy(src, path) -> dict[str, str]:
    """The CMU file with every joint renamed, a zero-offset joint at each hip and metres;
    returns old name -> new name (the inserted hip joints under their own names)."""
    bvh = parse_bvh(src)
    js = _joints(bvh)
    names = {j.name: f"bone{i:02d}" for i, j in enumerate(js)}
    for j in js:
        j.name, j.parent = names[j.name], names.get(j.parent)
    for side in ("Left", "Right"):
        _insert_below(js, names[f"{side}UpLeg"], f"{side[0]}hipfix")
    _in_metres(js)
    _write(js, bvh.frame_time, path)
    return names


# CMU name -> 3ds-Max-style name; the clavicle joints go (they never rotate) and collars with an
# offset come in, so 'LeftShoulder' is the upper arm as in 3ds Max, and 'Neck' is CMU's Neck1.
MAX_NAMES = {"Hips": "Hips", "LowerBack": "Chest", "Spine": "Chest2", "Spine1": "Chest3", "Neck": "NeckBase",
             "Neck1": "Neck", "Head": "Head"}
for _s in ("Left", "Right"):
    MAX_NAMES |= {f"{_s}UpLeg": f"{_s}Hip", f"{_s}Leg": f"{_s}Knee", f"{_s}Foot": f"{_s}Ankle",
                  f"{_s}ToeBase": f"{_s}Toe", f"{_s}Arm": f"{_s}Shoulder", f"{_s}ForeArm": f"{_s}Elbow",
                  f"{_s}Hand": f"{_s}Wrist"}


def max_style_copy(src, path) -> None:
    """The CMU motion under a 3ds-Max-style skeleton: other names and hierarchy (no hip or
    clavicle joints at the pelvis and chest, collars half way to the shoulders, no fingers),
    ZXY rotation channels, metres. Every joint left moves where it did in the CMU file."""
    bvh = parse_bvh(src)
    js = _joints(bvh)
    for side, s in (("Left", "L"), ("Right", "R")):
        _remove(js, f"{s}HipJoint")
        _remove(js, f"{side}Shoulder")
        hand = next(j for j in js if j.name == f"{side}Hand")
        index = next(j for j in js if j.name == f"{side}HandIndex1")
        hand.end_site = index.offset + index.end_site
        _drop_subtree(js, f"{side}FingerBase")
        _drop_subtree(js, f"{s}Thumb")
    for j in js:
        j.name, j.parent = MAX_NAMES[j.name], MAX_NAMES.get(j.parent)
    for side in ("Left", "Right"):
        arm = next(j for j in js if j.name == f"{side}Shoulder")
        _insert_below(js, "Chest3", f"{side}Collar")
        for other in _children(js, f"{side}Collar"):
            if other is not arm:  # only the arm hangs from its collar
                other.parent = "Chest3"
        collar = next(j for j in js if j.name == f"{side}Collar")
        collar.offset, arm.offset = arm.offset / 2, arm.offset / 2
    _reorder(js, "ZXY")
    _in_metres(js)
    _write(js, bvh.frame_time, path)


MAX_MAPPING = {MAX_NAMES[k]: v for k, v in CMU_MAPPING.items()}


def test_the_guess_for_every_cmu_file_is_the_builtin_mapping(mocap_dir):
    for path in mocap_files():
        assert as_mapping(guess_mapping(parse_bvh(path))) == CMU_MAPPING, path.name


def test_a_renamed_copy_with_hip_joints_in_metres_imports_with_the_same_fit(tmp_path, mocap_dir, importer):
    renamed = tmp_path / "renamed.bvh"
    names = renamed_copy(mocap_dir / CLIP, renamed)
    guessed = as_mapping(guess_mapping(parse_bvh(renamed)))
    expected = {names[k]: v for k, v in CMU_MAPPING.items()}
    for side in ("Left", "Right"):  # the bone to the knee starts at the inserted joint
        expected[f"{side[0]}hipfix"] = expected.pop(names[f"{side}UpLeg"])
    assert guessed == expected
    want = importer.import_file(mocap_dir / CLIP)
    got = ClipImporter(guessed).import_file(renamed)
    assert got.num_frames == want.num_frames and got.cyclic == want.cyclic
    assert got.fit_error_mean == pytest.approx(want.fit_error_mean, abs=1e-5)
    assert got.fit_error_max == pytest.approx(want.fit_error_max, abs=1e-4)


def test_a_max_style_skeleton_round_trip_through_the_cli(tmp_path, mocap_dir, importer, capsys):
    """The three-line workflow: the import fails saying what to do, `mocap mapping` writes a
    commented mapping with the right bodies, and the import with it fits as the CMU file does."""
    dance = tmp_path / "dance.bvh"
    max_style_copy(mocap_dir / CLIP, dance)
    lib, mapping = tmp_path / "lib.h5", tmp_path / "dance_map.txt"
    assert main(["mocap", "import", str(dance), "--library", str(lib)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "hierarchy cannot be mapped" in err[0] and "--mapping FILE" in err[0], err
    assert f"hvc mocap mapping {dance} --out" in err[0] and "mocap mapping --help" in err[0], err
    assert not lib.exists()
    assert main(["mocap", "mapping", str(dance), "--out", str(mapping)]) == 0
    assert "hvc mocap import" in capsys.readouterr().out
    assert load_mapping(mapping) == MAX_MAPPING
    for line in mapping.read_text().splitlines():
        if line and not line.startswith("#"):
            assert "  # " in line, line  # every guessed line says what it was taken for
    assert main(["mocap", "mapping", str(dance), "--out", str(mapping)]) == 2  # an edited file is kept
    assert "--overwrite" in capsys.readouterr().err
    assert main(["mocap", "import", str(dance), "--library", str(lib), "--mapping", str(mapping), "--json"]) == 0
    row = json.loads(capsys.readouterr().out)[0]
    want = importer.import_file(mocap_dir / CLIP)
    assert row["fit_error_mean_m"] <= 0.05
    assert row["fit_error_mean_m"] == pytest.approx(want.fit_error_mean, abs=2e-4)


def test_left_and_right_come_from_the_rest_pose_not_the_names(tmp_path, mocap_dir):
    """Swap every Left/Right in the names: the guess keeps the limbs' real sides and says the
    names disagree."""
    swapped = tmp_path / "swapped.bvh"
    text = (mocap_dir / "82_18.bvh").read_text()
    swapped.write_text(text.replace("Left", "@").replace("Right", "Left").replace("@", "Right")
                       .replace("LHip", "@").replace("RHip", "LHip").replace("@", "RHip")
                       .replace("LThumb", "@").replace("RThumb", "LThumb").replace("@", "RThumb"))
    guesses = guess_mapping(parse_bvh(swapped))
    by_body = {g.body: g for g in guesses}
    assert by_body["lfemur"].joint == "RightUpLeg" and by_body["rhumerus"].joint == "LeftArm"
    assert "the name says right: check" in by_body["lfemur"].why


@pytest.mark.parametrize("name, side", [("LeftUpLeg", "l"), ("LHipJoint", "l"), ("r_knee", "r"), ("Hip.R", "r"),
                                        ("RightHand", "r"), ("Spine1", None), ("Leg", None), ("Left_Right", None)])
def test_side_from_name(name, side):
    assert side_from_name(name) == side
