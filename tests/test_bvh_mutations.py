"""A shipped BVH mutated many ways: every outcome is an import or one clear error line, and a
header's counts cannot make the importer allocate more than the file holds."""
import random
import tracemalloc

import numpy as np
import pytest

from hvc_core.cli import main
from hvc_core.mocap.bvh import BvhError, parse_bvh
from hvc_core.mocap.clip_library import load_library

SOURCE = "82_18.bvh"  # 11 frames: the fastest clip to import


def _motion_start(lines: list[str]) -> int:
    return next(i for i, line in enumerate(lines) if line.startswith("Frame Time")) + 1


def _set_token(lines, rng, i, values):
    toks = lines[i].split()
    if toks:
        toks[rng.randrange(len(toks))] = rng.choice(values)
        lines[i] = " ".join(toks) + "\n"


def _mutate(text: str, kind: str, rng: random.Random) -> bytes:
    """One mutation of the file: the ways real files get broken, and some that attack it."""
    lines = text.splitlines(keepends=True)
    m = _motion_start(lines)
    if kind == "truncate":
        return text[:rng.randrange(len(text))].encode()
    if kind == "bad_token":
        _set_token(lines, rng, rng.randrange(len(lines)), ["nan", "inf", "-inf", "abc", "1e308", "0x10", "１", "--"])
    elif kind == "huge_value":
        _set_token(lines, rng, rng.randrange(m, len(lines)), ["1e200", "-3e38", "1e15", "1e300"])
    elif kind == "extra_value":
        i = rng.randrange(len(lines))
        lines[i] = lines[i].rstrip("\r\n") + " 0.5\n"
    elif kind == "drop_value":
        i = rng.randrange(len(lines))
        toks = lines[i].split()
        lines[i] = " ".join(toks[:-1]) + "\n"
    elif kind == "channel_count":
        i = rng.choice([i for i, line in enumerate(lines) if "CHANNELS" in line])
        lines[i] = lines[i].replace(lines[i].split()[1], rng.choice(["0", "2", "4", "7", "99999999999", "-3", "３", "²"]), 1)
    elif kind == "frame_time":
        lines[m - 1] = "Frame Time: " + rng.choice(["0", "-1", "nan", "1e300", "1e6", "100", "abc", "", "1e-300", "0.5"]) + "\n"
    elif kind == "frame_count":
        lines[m - 2] = "Frames: " + rng.choice(["0", "1000000000", "10000000", "99999999999999999999", "-5", "12",
                                                 "3", "1", "1.5", "²", "", "1e9"]) + "\n"
    elif kind == "garbage":
        pos = rng.randrange(len(text))
        junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
        return text[:pos].encode() + junk + text[pos:].encode()
    elif kind == "drop_line":
        del lines[rng.randrange(len(lines))]
    elif kind == "repeat_line":
        lines.insert(rng.randrange(len(lines)), lines[rng.randrange(len(lines))])
    elif kind == "harmless":  # changes any reader must take in its stride
        how = rng.randrange(4)
        if how == 0:
            return text.replace("\r\n", "\n").replace("\n", "\r\n").encode()
        if how == 1:
            lines = [line.replace("\t", "  ") for line in lines]
        elif how == 2:
            lines[m - 2] = f"Frames: {rng.randrange(1, 11)}\n"  # fewer than the file holds: the first ones
        else:
            lines.insert(rng.randrange(m, len(lines)), "\n")
    elif kind == "brace":
        return (text.replace("{", "", 1) if rng.random() < 0.5 else text.replace("}", "", 1)).encode()
    return "".join(lines).encode()


KINDS = ["truncate", "bad_token", "huge_value", "extra_value", "drop_value", "channel_count", "frame_time",
         "frame_count", "garbage", "drop_line", "repeat_line", "brace", "harmless"]


def test_every_mutation_imports_or_gives_one_clear_error_line(tmp_path, mocap_dir, capsys):
    lib = tmp_path / "lib.h5"
    assert main(["mocap", "import", str(mocap_dir / SOURCE), "--library", str(lib)]) == 0
    before = lib.read_bytes()
    capsys.readouterr()
    text = (mocap_dir / SOURCE).read_text()
    rng = random.Random(20240611)
    outcomes = {"imported": 0, "refused": 0}
    for n in range(78):  # every kind six times
        kind = KINDS[n % len(KINDS)]
        bad = tmp_path / f"m{n:02d}.bvh"
        bad.write_bytes(_mutate(text, kind, rng))
        code = main(["mocap", "import", str(bad), "--library", str(lib)])
        err = capsys.readouterr().err.strip().splitlines()
        if code == 0:
            clip = load_library(lib)[bad.stem]
            assert np.isfinite(clip.qpos).all() and np.isfinite(clip.qvel).all(), kind
            assert all(np.isfinite(v).all() for v in clip.features.values()), kind
            lib.write_bytes(before)
            outcomes["imported"] += 1
        else:
            assert kind != "harmless", err
            assert code == 2, (kind, code, err)
            assert len(err) == 1 and err[0].startswith(f"hvc: error: {bad}"), (kind, err)
            assert lib.read_bytes() == before, kind
            outcomes["refused"] += 1
    assert outcomes["imported"] >= 6 and outcomes["refused"] >= 40, outcomes
    assert not list(tmp_path.glob(".lib*"))  # no temp file left behind


@pytest.mark.parametrize("declared", [1_000_000_000, 10_000_000, 99_999_999_999_999_999_999])
def test_a_header_claiming_more_frames_than_the_file_holds(tmp_path, mocap_dir, declared, capsys):
    """The error names both counts, and memory stays that of the file (the old parser asked
    for declared × 96 floats before reading a line: 715 GiB for 10⁹)."""
    lines = (mocap_dir / SOURCE).read_text().splitlines(keepends=True)
    m = _motion_start(lines)
    lines[m - 2] = f"Frames: {declared}\n"
    bad = tmp_path / "claims.bvh"
    bad.write_text("".join(lines))
    tracemalloc.start()
    try:
        with pytest.raises(BvhError) as e:
            parse_bvh(bad)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20e6, peak
    msg = str(e.value)
    assert msg.startswith(f"{bad}:{len(lines) + 1}:"), msg
    assert f"declares {declared} frames (line {m - 1})" in msg and "holds 11 motion lines" in msg, msg
    lib = tmp_path / "lib.h5"
    assert main(["mocap", "import", str(bad), "--library", str(lib)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"hvc: error: {bad}:") and str(declared) in err[0]
    assert not lib.exists()


@pytest.mark.parametrize("old, new, words", [
    ("CHANNELS 3 Zrotation", "CHANNELS ３ Zrotation", "channel count of joint 'LHipJoint' as a whole number"),
    ("Frame Time: .0083333", "Frame Time: 1000000", "Frame Time above 0 and at most 1 s"),
    ("Frames: 11", "Frames: ²", "'Frames:' count as a whole number"),
])
def test_other_declared_counts_and_sizes_are_bounded(tmp_path, mocap_dir, old, new, words):
    """A channel count or frame count in other digits, or a frame time that would have the
    30 Hz resampling invent frames (10⁶ s × 30 Hz × 11), is one clear error."""
    text = (mocap_dir / SOURCE).read_text()
    assert old in text
    bad = tmp_path / "bad.bvh"
    bad.write_text(text.replace(old, new, 1))
    with pytest.raises(BvhError, match=words):
        parse_bvh(bad)
