import json
import shutil
import subprocess
import sys

import pytest

from hvc_core.cli import main
from tests.synthetic import TWO_JOINT

HVC = [sys.executable, "-m", "hvc_core"]


def run(args):
    p = subprocess.run(HVC + args, capture_output=True, text=True, timeout=300)
    return p.returncode, p.stdout, p.stderr


def test_import_json_and_list(tmp_path, mocap_dir, capsys):
    lib = tmp_path / "lib.h5"
    assert main(["mocap", "import", str(mocap_dir / "09_04.bvh"), str(mocap_dir / "77_02.bvh"),
                 "--library", str(lib), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["id"] for r in rows] == ["09_04", "77_02"]
    for r in rows:
        assert {"id", "frames", "duration_s", "fit_error_mean_m", "fit_error_max_m", "cyclic"} <= set(r)
        assert r["fit_error_mean_m"] <= 0.05
    assert rows[0]["cyclic"] is True and rows[1]["cyclic"] is False
    assert main(["mocap", "list", "--library", str(lib), "--json"]) == 0
    assert [r["id"] for r in json.loads(capsys.readouterr().out)] == ["09_04", "77_02"]


def test_duplicate_refused_unless_overwrite(tmp_path, mocap_dir, capsys):
    lib = tmp_path / "lib.h5"
    src = str(mocap_dir / "82_18.bvh")
    assert main(["mocap", "import", src, "--library", str(lib)]) == 0
    before = lib.read_bytes()
    assert main(["mocap", "import", src, "--library", str(lib)]) == 2
    err = capsys.readouterr().err
    assert "already exist" in err and "--overwrite" in err
    assert lib.read_bytes() == before
    assert main(["mocap", "import", src, "--library", str(lib), "--overwrite"]) == 0


def _bad_variants(tmp_path, mocap_dir):
    good = (mocap_dir / "82_18.bvh").read_text()
    lines = good.splitlines(keepends=True)
    motion = next(i for i, line in enumerate(lines) if line.startswith("Frame Time")) + 1
    out = {}
    out["truncated"] = "".join(lines[:-3]), motion + 8 + 1, "truncated"
    short = lines.copy()
    short[motion + 2] = " ".join(short[motion + 2].split()[:-1]) + "\n"
    out["wrong_count"] = "".join(short), motion + 3, "expected 96 numbers, got 95"
    nonnum = lines.copy()
    nonnum[motion + 1] = nonnum[motion + 1].replace(" ", " x7 ", 1)
    out["non_numeric"] = "".join(nonnum), motion + 2, "expected"
    nan = lines.copy()
    toks = nan[motion + 4].split()
    toks[5] = "NaN"
    nan[motion + 4] = " ".join(toks) + "\n"
    out["nan"] = "".join(nan), motion + 5, "NaN"
    out["unmappable"] = TWO_JOINT, None, "hierarchy cannot be mapped"
    return out


@pytest.mark.parametrize("case", ["truncated", "wrong_count", "non_numeric", "nan", "unmappable", "missing"])
def test_bad_input_one_line_error_and_library_unchanged(tmp_path, mocap_dir, case):
    lib = tmp_path / "lib.h5"
    shutil.copy(mocap_dir / "77_02.bvh", tmp_path / "77_02.bvh")
    assert main(["mocap", "import", str(tmp_path / "77_02.bvh"), "--library", str(lib)]) == 0
    before = lib.read_bytes()
    bad = tmp_path / "bad_clip.bvh"
    if case != "missing":
        text, line, words = _bad_variants(tmp_path, mocap_dir)[case]
        bad.write_text(text)
    else:
        line, words = None, "file not found"
    # A good clip before the bad one in the same call must not be written either.
    code, out, err = run(["mocap", "import", str(mocap_dir / "09_04.bvh"), str(bad), "--library", str(lib)])
    assert code != 0
    lines = [x for x in err.strip().splitlines() if x.startswith("hvc: error:")]
    assert len(lines) == 1, err
    msg = lines[0]
    assert str(bad) in msg and words in msg, msg
    if line is not None:
        assert f"{bad}:{line}:" in msg, msg
    assert lib.read_bytes() == before
    assert not list(tmp_path.glob(".lib*"))  # no temp file left behind


def test_corrupt_library_is_refused(tmp_path, mocap_dir):
    lib = tmp_path / "lib.h5"
    lib.write_bytes(b"not hdf5")
    code, _, err = run(["mocap", "import", str(mocap_dir / "82_18.bvh"), "--library", str(lib)])
    assert code == 2 and "not a readable HDF5 clip library" in err
    assert lib.read_bytes() == b"not hdf5"


@pytest.mark.parametrize("cmd", [[], ["mocap"], ["mocap", "import"], ["mocap", "mapping"], ["mocap", "list"], ["mocap", "show"],
                                 ["bench"], ["bench", "env"], ["bench", "train"], ["bench", "refine"], ["demo"], ["train-ll"],
                                 ["refine-ll"], ["eval-ll"],
                                 ["fragments"], ["fragments", "build"], ["fragments", "list"], ["app"], ["zoo"],
                                 ["zoo", "export"]])
def test_help_on_every_subcommand(cmd):
    code, out, _ = run(cmd + ["--help"])
    assert code == 0 and "usage: hvc" in out


def test_show_and_video(tmp_path, capsys):
    video = tmp_path / "ref.mp4"
    assert main(["mocap", "show", "09_04", "--video", str(video), "--loops", "1", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["id"] == "09_04" and info["cyclic"] is True
    assert video.stat().st_size > 10_000
    import imageio.v3 as iio
    frames = iio.imread(video)
    assert frames.shape[0] == info["frames"] and frames.std() > 5


def test_show_unknown_clip(capsys):
    assert main(["mocap", "show", "nope"]) == 2
    assert "no clip 'nope'" in capsys.readouterr().err
