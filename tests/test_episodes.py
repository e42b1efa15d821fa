"""Recorded episodes: an untrained agent's episode recorded in memory and on disk, its
index row, and its video (third-person from the recorded states | egocentric frames)."""
from __future__ import annotations

import numpy as np

from analyses.episodes import episode_index, episode_video, third_person_frames
from hvc_core.highlevel.actor import build_agent, build_env
from hvc_core.highlevel.config import preset_config
from hvc_core.highlevel.evaluate import resimulate, run_episode
from hvc_core.runs.records import read_record, write_record


def test_recorded_walls_episode_video_and_index(tmp_path):
    cfg = preset_config("walls", "fragments")
    env, dec = build_env(cfg, 0)
    env.depth = True
    agent = build_agent(cfg, env, dec, 0)
    stats, rec = run_episode(agent, cfg, env, dec, seed=11, record=True)
    n = stats["length"]
    st = rec["steps"]
    assert st["frame"].shape == (n, 64, 64, 3) and st["frame"].dtype == np.uint8
    assert st["depth"].shape == (n, 64, 64) and st["depth"].dtype == np.uint16 and st["depth"].max() > 0
    rec["attrs"].update(checkpoint="none", checkpoint_sha256="", fragments="hvc_core/data/fragments.json",
                        fragments_sha256="")
    path = write_record(tmp_path / "run" / "episodes" / "episode_11.h5", rec["attrs"], rec["initial"], rec["layout"],
                        st, rec["decisions"])
    back = read_record(path)
    assert np.array_equal(back["steps"]["frame"], st["frame"]) and back["layout"] == rec["layout"]
    rows = episode_index(tmp_path / "run")
    assert rows == [{"file": "episode_11.h5", "path": str(path), "task": "walls", "controller": "fragments", "seed": 11,
                     "return": stats["return"], "length": n, "mean_distance_m": stats["measure"]}]
    third = third_person_frames(back, width=96, height=96)
    assert len(third) == n and third[0].shape == (96, 96, 3) and np.std(third[0]) > 5
    assert not np.array_equal(third[0], third[-1])  # the walker moved
    video = episode_video(back, out=tmp_path / "e.mp4", every=2)
    assert video[4:8] == b"ftyp" and (tmp_path / "e.mp4").stat().st_size == len(video)
    again = resimulate(back)
    assert again["same_start"]
    np.testing.assert_allclose(again["rewards"], st["reward"], atol=1e-9)
    env.close()


def test_recorded_state_is_the_observed_one():
    """Each recorded step's physics state is the one its observation came from: the record's
    proprioception at step t equals the proprioception of its recorded qpos/qvel."""
    from hvc_core.highlevel.agent import agent_proprio
    cfg = preset_config("go_to_target", "fragments")
    env, dec = build_env(cfg, 0)
    agent = build_agent(cfg, env, dec, 0)
    _, rec = run_episode(agent, cfg, env, dec, seed=3, record=True)
    st = rec["steps"]
    assert np.array_equal(st["qpos"][0], rec["initial"]["qpos"])
    for t in (1, len(st["qpos"]) - 1):
        env.data.qpos[:], env.data.qvel[:] = st["qpos"][t], st["qvel"][t]
        import mujoco
        mujoco.mj_forward(env.model, env.data)
        p = agent_proprio(env.observation())
        s = env.sim.sim.proprio_slices
        for k in ("joints_pos", "joints_vel", "appendages_pos", "world_zaxis"):
            np.testing.assert_allclose(p[s[k]], st["proprio"][t][s[k]], atol=1e-5, err_msg=k)
    env.close()
