"""analyses/occlusion.py and `hvc analyse occlusion` on the shipped walls agent and its
recorded episodes: the closed-loop rebuild reproduces the recorded episode (sampled from the
record's seed) and is deterministic; an identity mask changes nothing; salient_mask picks the
top pixels; blanking every frame changes a sampled decision; the live single-frame saliency equals
the record's; the check's table against its rows; the CLI's error for a record without frames."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from analyses import occlusion as O
from analyses.records_io import REPO, agent_of, load_records
from analyses.saliency import DecisionInput, gradient_map, saliency

WALLS = REPO / "hvc_core" / "data" / "agents" / "walls-fragments" / "episodes"
GTT = REPO / "hvc_core" / "data" / "agents" / "go_to_target-fragments" / "episodes"


@pytest.fixture(scope="module")
def walls():
    torch.set_num_threads(1)
    recs = load_records([WALLS])
    agent = agent_of(recs[0])
    env = O.episode_env(recs[0])
    yield agent, recs, env
    env[0].close()


def test_sampled_rollout_reproduces_the_record(walls):
    agent, recs, env = walls
    for rec in recs:
        r = O.occluded_rollout(agent, rec, None, greedy=False, frames=True, env=env)
        dec = rec["steps"]["decision"]
        assert r["actions"] == rec["steps"]["action"][dec].tolist()
        assert np.array_equal(r["steps"], np.flatnonzero(dec))
        assert r["return"] == rec["attrs"]["return"] and r["length"] == rec["attrs"]["length"]
        assert np.array_equal(r["frames"], rec["steps"]["frame"])  # the agent saw the recorded frames


def test_identity_mask_reproduces_the_greedy_baseline_deterministically(walls):
    agent, recs, env = walls
    rec = recs[0]
    base = O.occluded_rollout(agent, rec, None, env=env)
    same = O.occluded_rollout(agent, rec, lambda f, t: f.copy(), env=env)
    fresh = O.occluded_rollout(agent, rec, lambda f, t: f)  # its own env
    for r in (same, fresh):
        assert r["actions"] == base["actions"] and r["return"] == base["return"] and r["length"] == base["length"]
        assert r["pixels_changed"] == 0.0
    assert base["policy"] == "greedy" and len(base["actions"]) >= 2


def test_salient_mask_selects_the_top_pixels(walls):
    agent, recs, _ = walls
    maps = saliency(agent, recs[0], method="gradient")["raw"]
    for fraction in (0.1, 0.25):
        m = O.salient_mask(maps, fraction)
        assert m.shape == maps.shape and m.dtype == bool
        assert (m.reshape(len(m), -1).sum(1) == round(fraction * 4096)).all()
        for mp, mk in zip(maps, m):
            assert mp[mk].min() >= mp[~mk].max()
    hand = np.arange(16, dtype=float).reshape(1, 4, 4)
    assert np.array_equal(np.flatnonzero(O.salient_mask(hand, 0.25)), [12, 13, 14, 15])
    rng = np.random.default_rng(0)
    for how in O.CONTROLS:
        c = O.control_mask(m[0], maps[0], rng, how)
        assert c.sum() == m[0].sum()
    least = O.control_mask(m[0], maps[0], rng, "least")
    assert maps[0][least].max() <= maps[0][~least].min()


def test_live_single_frame_map_equals_the_records(walls):
    agent, recs, _ = walls
    rec, i = recs[1], 3
    x = DecisionInput(agent, rec, i)
    t = x.t
    s = rec["steps"]
    live = DecisionInput.of_step(agent, s["proprio"][t], s["prev_reward"][t], s["prev_action"][t],
                                 (s["h"][t], s["c"][t]), s["frame"][t], int(s["action"][t]),
                                 mask=rec["decisions"]["probs"][i] > 0)
    np.testing.assert_array_equal(gradient_map(live), gradient_map(x))


def test_blanking_every_frame_changes_a_decision(walls):
    """Sampled with the record's seed (the same draws on both runs): the frames reach the
    policy. Greedily, the shipped agent keeps its fragment on these 20 steps either way."""
    agent, recs, env = walls
    rec = recs[0]
    base = O.occluded_rollout(agent, rec, None, max_steps=20, env=env, greedy=False)
    blank = O.occluded_rollout(agent, rec, lambda f, t: O.occlude(f, np.ones(f.shape[:2], bool), "mean"),
                               max_steps=20, env=env, greedy=False)
    assert base["cut"] and base["length"] == 20 and blank["pixels_changed"] > 0.9
    m = min(len(base["actions"]), len(blank["actions"]))
    assert base["actions"][:m] != blank["actions"][:m]


def test_occlusion_check_table_rows_and_provenance(walls):
    agent, recs, _ = walls
    r = O.occlusion_check(agent, recs, fraction=0.1, seed=0, max_steps=12)
    rows = r["records"]
    assert [t["condition"] for t in r["conditions"]] == list(O.CONDITIONS) and len(rows) == 2
    none, sal, ctl = r["conditions"]
    assert none["changed"] == 0 and none["mean_abs_return_change"] == 0 and none["mean_logp_drop"] == 0
    for t in (sal, ctl):
        c = t["condition"]
        assert t["changed"] == sum(row[c]["changed"] for row in rows)
        assert t["compared"] == sum(min(row["none"]["decisions"], row[c]["decisions"]) for row in rows)
        assert t["mean_return"] == pytest.approx(np.mean([row[c]["return"] for row in rows]))
        assert all(len(row[c]["logp_drop"]) == row[c]["decisions"] for row in rows)
        assert all(0.02 < row[c]["pixels_changed"] <= 0.1 for row in rows)  # blur leaves flat pixels unchanged
    assert r["verdict"] in ("holds", "does not hold", "mixed") or r["verdict"].startswith("no change")
    p = r["provenance"]
    assert p["checkpoint_sha256"] == recs[0]["attrs"]["checkpoint_sha256"] and p["episode_seeds"] == [0, 1]
    assert p["pixels_per_decision"] == 410 and p["policy"] == "greedy"
    again = O.occlusion_check(agent, recs, fraction=0.1, seed=0, max_steps=12)
    assert again["conditions"] == r["conditions"]  # seeded: the same control masks


def test_cli_refuses_a_record_without_frames(capsys):
    from hvc_core.cli import main
    assert main(["analyse", "occlusion", str(GTT / "episode_0.h5"), "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hvc: error: ") and "occlusion needs egocentric frames" in err[0]
    assert main(["analyse", "occlusion", str(WALLS), "--fraction", "1.5"]) == 2
    assert "--fraction must be in (0, 1]" in capsys.readouterr().err
    assert main(["analyse", "decisions", str(WALLS), "--fraction", "0.2"]) == 2
    assert "--fraction is for the occlusion analysis" in capsys.readouterr().err


def test_cli_json(capsys, tmp_path):
    from hvc_core.cli import main
    assert main(["analyse", "occlusion", str(WALLS / "episode_0.h5"), "--json", "--seed", "3",
                 "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["analysis"] == "occlusion" and out["provenance"]["seed"] == 3 and out["provenance"]["episodes"] == 1
    assert len(out["conditions"]) == 3 and "frames" not in out["records"][0]["salient"]
    assert (tmp_path / "summary.json").is_file() and len(list(tmp_path.glob("occlusion_*.png"))) == 1
