"""3-D views: points lifted from a recorded walls episode's depth lie on the arena's
surfaces (the floor at z = 0, nothing below it, inside the corridor), and export to .ply and
an offscreen PNG."""
from __future__ import annotations

import numpy as np
import pytest

from analyses.view3d import episode_cloud, render_png, step_points, trajectory, write_ply
from hvc_core.highlevel.actor import build_agent, build_env
from hvc_core.highlevel.config import preset_config
from hvc_core.highlevel.evaluate import run_episode


@pytest.fixture(scope="module")
def record():
    cfg = preset_config("walls", "fragments")
    env, dec = build_env(cfg, 0)
    env.depth = True
    agent = build_agent(cfg, env, dec, 0)
    _, rec = run_episode(agent, cfg, env, dec, seed=4, record=True)
    import mujoco
    g = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, "wall_0")
    rec["wall_0"] = (env.model.geom_pos[g].copy(), env.model.geom_size[g].copy())
    env.close()
    return rec


def test_depth_points_lie_on_the_arena(record):
    p, c = step_points(record, 0)
    assert len(p) > 1000 and c.shape == p.shape and c.min() >= 0 and c.max() <= 1
    assert p[:, 2].min() > -0.03  # nothing below the floor
    assert np.all(np.abs(p[:, 1]) < 5.2)  # inside the 10 m wide corridor
    # the first wall's near face (x = wall x − half thickness) and the floor (z = 0), within
    # 1 cm, are most of what the agent sees at the start, facing down the corridor
    pos, size = record["wall_0"]
    face = (np.abs(p[:, 0] - (pos[0] - size[0])) < 0.01) & (np.abs(p[:, 1] - pos[1]) < size[1] + 0.01)
    floor = np.abs(p[:, 2]) < 0.01
    assert face.sum() > 100 and (face | floor).mean() > 0.6
    sal = np.zeros((64, 64))
    sal[:32] = 1.0
    _, cs = step_points(record, 0, colour_by=sal)
    assert not np.allclose(cs, c)


def test_ply_and_png(record, tmp_path):
    import imageio.v2 as imageio
    import open3d as o3d
    P, C = episode_cloud(record, every=5)
    out = write_ply(P, C, tmp_path / "scene.ply")
    back = o3d.io.read_point_cloud(str(out))
    assert len(back.points) == len(P)
    traj = trajectory(record)
    assert traj.shape == (len(record["steps"]["reward"]), 3) and abs(traj[0, 0] - 0.5) < 1e-6
    png = render_png(P, C, tmp_path / "scene.png", path_points=traj, width=320, height=240)
    img = imageio.imread(png)
    assert img.shape == (240, 320, 3) and img.std() > 5


def test_cli_view3d_and_comparison_json(record, tmp_path):
    """`hvc analyse view3d` (records with depth) and `hvc analyse comparison` (a sweep
    folder) print pure JSON with --json and write their figures with --out."""
    import json
    import subprocess
    import sys
    from hvc_core.runs.records import write_record
    rec = {k: v for k, v in record.items() if k != "wall_0"}
    rec["attrs"].update(checkpoint="none", checkpoint_sha256="", fragments="", fragments_sha256="")
    run = tmp_path / "run"
    write_record(run / "episodes" / "episode_4.h5", rec["attrs"], rec["initial"], rec["layout"], rec["steps"],
                 rec["decisions"])
    r = subprocess.run([sys.executable, "-m", "hvc_core", "analyse", "view3d", str(run), "--json", "--out",
                        str(tmp_path / "out")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-1500:]
    out = json.loads(r.stdout)
    assert out["records"][0]["points"] > 1000 and (tmp_path / "out" / "scene_run_4.ply").is_file()
    sweep = tmp_path / "sweep"
    d = sweep / "a-seed0"
    d.mkdir(parents=True)
    (d / "metrics.jsonl").write_text("".join(json.dumps({"learner_steps": s, "env_steps": s, "episode_return": s / 10})
                                             + "\n" for s in (0, 10, 20)))
    (sweep / "index.json").write_text(json.dumps({"name": "x", "runs": [{"name": "a-seed0", "folder": "a-seed0",
                                                                          "label": "a", "seed": 0}]}))
    r = subprocess.run([sys.executable, "-m", "hvc_core", "analyse", "comparison", str(sweep), "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-1500:]
    res = json.loads(r.stdout)["sweeps"]["sweep"]
    assert res["final_iqm"][0]["iqm"] == 1.0  # the mean of its last 3 logged returns and res["groups"] == {"a": ["a-seed0"]}
    r = subprocess.run([sys.executable, "-m", "hvc_core", "analyse", "ablations", str(run)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 2 and "not a sweep folder" in r.stderr
