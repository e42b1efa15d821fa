"""`hvc analyse steering`: the shipped steerable controller driven with constant inputs."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from analyses.steering import steering_response


def test_steering_response_measures_turning_and_running():
    r = steering_response(inputs=(-1.5, 0.0, 1.5), trials=2, cycles=3, seed=0)
    rows = {row["u"]: row for row in r["rows"]}
    assert r["commanded_gain"] == 0.5 and r["cycle_steps"] == 24
    assert [row["commanded_rad_s"] for row in r["rows"]] == [-0.75, 0.0, 0.75]
    # it runs the 09_04 cycle (about 3 m/s) and turns the way u says, if by less than trained
    assert all(row["speed_m_s"] > 2.0 for row in r["rows"])
    assert rows[1.5]["yaw_rate_rad_s"] > rows[0.0]["yaw_rate_rad_s"] > rows[-1.5]["yaw_rate_rad_s"]
    assert 0 < r["fitted_gain"] < r["commanded_gain"]
    expected = np.polyfit([-1.5, 0.0, 1.5], [rows[u]["yaw_rate_rad_s"] for u in (-1.5, 0.0, 1.5)], 1)[0]
    assert r["fitted_gain"] == pytest.approx(expected)
    for row in r["rows"]:
        lo, hi = row["yaw_rate_ci95"]
        assert lo <= row["yaw_rate_rad_s"] <= hi and 0.0 <= row["fell_fraction"] <= 1.0
    one = steering_response(inputs=(0.0,), trials=1, cycles=2, seed=3)
    assert one["fitted_gain"] is None and one == \
        steering_response(inputs=(0.0,), trials=1, cycles=2, seed=3)  # seeded
    with pytest.raises(ValueError, match="outside"):
        steering_response(inputs=(2.0,), trials=1)


def test_cli_steering_refuses_what_is_not_for_it():
    r = subprocess.run([sys.executable, "-m", "hvc_core", "analyse", "steering", "runs/x"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "takes only --trials, --seed and --json (got runs/x)" in r.stderr
    r = subprocess.run([sys.executable, "-m", "hvc_core", "analyse", "steering", "--trials", "1", "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert out["analysis"] == "steering" and len(out["rows"]) == 5 and out["trials"] == 1
