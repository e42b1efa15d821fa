"""The workbench's analyses (analyses/saliency, transitions, query_keys, decisions) and
`hvc analyse`: saliency against captum and under model randomisation, one shared scale,
transition counts and usage on hand-made records, the query-key PCA, decision tables lined
up with real records, and the CLI's summary, provenance and errors."""
from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from analyses import decisions as D
from analyses import query_keys as Q
from analyses import saliency as S
from analyses import transitions as T
from analyses.records_io import agent_of, library_of, load_records

REPO = Path(__file__).resolve().parents[1]


def _hvc(*args):
    r = subprocess.run([sys.executable, "-m", "hvc_core", *map(str, args)], cwd=REPO, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return r


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two tiny runs with recorded episodes: walls (vision, fragments) and go-to-target (query)."""
    root = tmp_path_factory.mktemp("analyses")
    out = {}
    for name, task, controller in (("walls", "walls", "fragments"), ("q", "go_to_target", "query")):
        run = root / name
        _hvc("train-hl", "--task", task, "--controller", controller, "--run", run, "--steps", "100", "--serial",
             "--log-every", "100", "--checkpoint-every", "100", "--json")
        _hvc("eval-hl", run, "--episodes", "2", "--record", "--json")
        out[name] = run
    torch.set_num_threads(1)
    return out


@pytest.fixture(scope="module")
def walls(runs):
    recs = load_records([runs["walls"]])
    return agent_of(recs[0]), recs


# --- saliency ----------------------------------------------------------------------------------
def test_rebuilt_input_reproduces_the_recorded_log_prob(walls):
    agent, recs = walls
    r = S.raw_maps(agent, recs[0])
    assert len(r["steps"]) == int(recs[0]["steps"]["decision"].sum()) > 1
    np.testing.assert_allclose(r["log_prob"], recs[0]["decisions"]["log_prob"], atol=1e-4)


def test_gradient_map_equals_captum_saliency(walls):
    from captum.attr import Saliency
    agent, recs = walls
    raw = S.raw_maps(agent, recs[0])["raw"]
    for i in (0, len(raw) - 1):
        x = S.DecisionInput(agent, recs[0], i)
        frame = x.frame.unsqueeze(0).requires_grad_(True)
        ref = Saliency(x.log_prob).attribute(frame, abs=True)[0].mean(-1).numpy()
        assert ref.max() > 0
        assert np.abs(raw[i] - ref).max() <= 1e-6 * ref.max()
        # and by hand: (1/3) Σ_c |∂ log π / ∂ I_c|
        (g,) = torch.autograd.grad(x.log_prob(frame).sum(), frame)
        np.testing.assert_allclose(raw[i], g[0].abs().sum(-1).numpy() / 3, rtol=1e-6, atol=0)


def test_maps_change_when_the_weights_are_reinitialised(walls):
    from scipy.stats import spearmanr
    agent, recs = walls
    a = S.raw_maps(agent, recs[0])["raw"]
    rand = S.randomised(agent)
    assert not torch.equal(rand.encoder.fc.weight, agent.encoder.fc.weight)
    b = S.raw_maps(rand, recs[0])["raw"]
    assert spearmanr(a.ravel(), b.ravel())[0] < 0.5
    # the same agent gives the same maps: the check has power only through the weights
    np.testing.assert_array_equal(S.raw_maps(agent, recs[0])["raw"], a)


def test_one_clip_and_normaliser_across_records(walls):
    agent, recs = walls
    both = S.saliency_set(agent, recs)
    raw = np.concatenate([r["raw"] for r in both])
    g = np.percentile(raw, 99)
    assert both[0]["clip"] == both[1]["clip"] == pytest.approx(g) and both[0]["norm"] == pytest.approx(g)
    for r in both:
        assert r["maps"].shape == (len(r["steps"]), 64, 64) and r["maps"].dtype == np.float32
        assert r["maps"].min() >= 0 and r["maps"].max() <= 1
        np.testing.assert_allclose(r["maps"], np.minimum(r["raw"], g) / g, rtol=1e-6)
    assert np.mean(np.concatenate([r["maps"] for r in both]) == 1.0) == pytest.approx(0.01, abs=0.003)
    # passing the set's scale to one record reproduces its maps; its own scale differs
    alone = S.saliency(agent, recs[1], clip=both[0]["clip"], norm=both[0]["norm"])
    np.testing.assert_array_equal(alone["maps"], both[1]["maps"])
    assert S.saliency(agent, recs[1])["clip"] != both[0]["clip"]
    wider = S.saliency(agent, recs[1], clip=g, norm=2 * g)
    assert wider["maps"].max() == pytest.approx(0.5)
    with pytest.raises(ValueError, match="below clip"):
        S.saliency(agent, recs[1], clip=g, norm=g / 2)


def test_perturbation_integrated_gradients_and_smoothgrad(walls):
    agent, recs = walls
    rec = recs[0]
    p = S.saliency(agent, rec, method="perturbation", decisions=slice(0, 2))
    assert p["maps"].shape == (2, 64, 64) and p["maps"].max() == pytest.approx(1.0)
    # a flat frame is unchanged by blurring: no perturbation moves π or V
    flat = {**rec, "steps": {**rec["steps"], "frame": np.full_like(rec["steps"]["frame"], 128)}}
    for target in ("actor", "critic"):
        assert S.raw_maps(agent, flat, "perturbation", target, decisions=[0])["raw"].max() < \
            1e-6 * S.raw_maps(agent, rec, "perturbation", target, decisions=[0])["raw"].max()
    # SmoothGrad without noise is the gradient map
    x = S.DecisionInput(agent, rec, 0)
    g = S.gradient_map(x)
    np.testing.assert_allclose(S._captum_map(x, "smoothgrad", "actor", nt_samples=3, nt_stdev=0.0), g,
                               rtol=1e-4, atol=1e-5 * g.max())
    ig = S.saliency(agent, rec, method="integrated_gradients", decisions=[0], ig_steps=8)
    assert ig["maps"].shape == (1, 64, 64) and 0 <= ig["maps"].min() and ig["maps"].max() == pytest.approx(1.0)


def test_overlay_and_video(walls, tmp_path):
    import imageio.v2 as imageio
    agent, recs = walls
    rec = recs[0]
    r = S.saliency(agent, rec)
    frame = rec["steps"]["frame"][0]
    assert np.array_equal(S.overlay(frame, np.zeros((64, 64))), frame)  # no saliency: the frame as it was
    hot = S.overlay(frame, np.ones((64, 64)), alpha=1.0)
    assert np.array_equal(hot[10, 10], S.colourise(np.array(1.0)))  # full saliency: the map's top colour
    frames = S.saliency_frames(rec, r["maps"], r["steps"], scale=2)
    assert len(frames) == len(rec["steps"]["frame"]) and frames[0].shape == (128, 256, 3)
    assert np.array_equal(frames[0][::2, ::2][:, :64], rec["steps"]["frame"][0])
    out = S.saliency_video(rec, r["maps"], tmp_path / "s.mp4", r["steps"])
    with imageio.get_reader(out, format="FFMPEG") as video:
        assert video.count_frames() == len(rec["steps"]["frame"])


def test_saliency_refuses_a_task_without_camera(runs):
    recs = load_records([runs["q"]])
    with pytest.raises(ValueError, match="no camera"):
        S.saliency(agent_of(recs[0]), recs[0])


# --- transitions on hand-made records ------------------------------------------------------------
def _library():
    """Two clips stored out of time order: positions → (clip, index)."""
    rows = [("A", 1), ("B", 0), ("A", 0), ("B", 1), ("A", 2)]
    return {"fragments": [{"id": p, "clip": c, "index": j, "start_key": [float(p)] * 2, "end_key": [p * p, -p]}
                          for p, (c, j) in enumerate(rows)]}


def _record(actions, steps, length, rewards=None, controller="fragments"):
    action = np.zeros(length, int)
    decision = np.zeros(length, bool)
    for a, s in zip(actions, steps):
        decision[s] = True
        action[s:] = a
    reward = np.zeros(length) if rewards is None else np.asarray(rewards, float)
    return {"attrs": {"controller": controller}, "steps": {"action": action, "decision": decision, "reward": reward},
            "decisions": {"step": np.asarray(steps)}}


def test_transition_density_orders_by_clip_then_time():
    lib = _library()
    r1 = _record([2, 0, 4, 1], [0, 3, 6, 9], 12)  # A0 A1 A2 B0
    r2 = _record([2, 0, 3], [0, 2, 4], 6)  # A0 A1 B1
    d = T.transition_density([r1, r2], lib)
    assert d["order"] == [2, 0, 4, 1, 3]  # A0 A1 A2 B0 B1
    assert d["clips"] == [{"clip": "A", "start": 0, "stop": 3}, {"clip": "B", "start": 3, "stop": 5}]
    assert d["boundaries"] == [3] and d["transitions"] == 5
    want = np.zeros((5, 5), int)
    want[0, 1] = 2  # A0 → A1 twice
    want[1, 2] = want[2, 3] = want[1, 4] = 1
    np.testing.assert_array_equal(d["counts"], want)
    np.testing.assert_allclose(d["density"][1], [0, 0, 0.5, 0, 0.5])
    np.testing.assert_allclose(d["density"].sum(1), [1, 1, 1, 0, 0])


def test_fragment_timeseries_and_usage():
    lib = _library()
    r = _record([2, 0, 4, 1], [0, 3, 6, 9], 12, rewards=[0, 0, 1, 0, 0, 0, 0, 0.5, 0, 0, 0, -1])
    s = T.fragment_timeseries(r, lib)
    np.testing.assert_array_equal(s["step"], [0, 3, 6, 9])
    np.testing.assert_array_equal(s["fragment"], [2, 0, 4, 1])
    assert s["clip"] == ["A", "A", "A", "B"]
    np.testing.assert_allclose(s["phase"], [0, 1 / 3, 2 / 3, 0])
    np.testing.assert_array_equal(s["reward_steps"], [2, 7])
    u = T.usage_table([r, _record([2, 2], [0, 1], 2)], lib)
    assert u == [{"clip": "A", "fragments": 3, "used": 3, "share": pytest.approx(5 / 6)},
                 {"clip": "B", "fragments": 2, "used": 1, "share": pytest.approx(1 / 6)}]
    with pytest.raises(ValueError, match="does not choose fragments"):
        T.transition_density([_record([0], [0], 1, controller="switching")], lib)


# --- query keys ---------------------------------------------------------------------------------------
def test_query_key_pca_matches_sklearn_on_the_agents_standardisation(runs):
    from sklearn.decomposition import PCA
    recs = load_records([runs["q"]])
    lib = library_of(recs[0])
    agent = agent_of(recs[0])
    mean, std = Q.key_stats(Path(recs[0]["attrs"]["checkpoint"]))
    np.testing.assert_array_equal(mean, agent.key_mean.numpy())
    keys = (Q.library_keys(lib) - mean) / std
    np.testing.assert_allclose(keys, agent.keys.numpy(), atol=1e-5)  # the agent's own standardised keys
    r = Q.query_keys(recs, lib, mean, std)
    pca = PCA(n_components=2).fit(keys)
    np.testing.assert_allclose(r["keys_2d"], pca.transform(keys), atol=1e-5)
    for rec, q2, s2 in zip(recs, r["queries_2d"], r["selected_2d"]):
        np.testing.assert_allclose(q2, pca.transform(rec["decisions"]["query"]), atol=1e-5)
        picked = rec["steps"]["action"][rec["steps"]["decision"]]
        np.testing.assert_allclose(s2, r["keys_2d"][picked], atol=1e-4)  # selected key = its fragment's key
    chosen = {int(a) for rec in recs for a in rec["steps"]["action"][rec["steps"]["decision"]]}
    assert r["fragments_selected"] == f"{len(chosen)}/{len(lib['fragments'])}"


def test_fragments_selected_counts_distinct_fragments():
    lib = _library()
    recs = [_record([2, 0, 2], [0, 1, 2], 3, controller="query"), _record([0, 4], [0, 1], 2, controller="query")]
    assert Q.fragments_selected(recs, lib) == "3/5"


# --- decisions --------------------------------------------------------------------------------------
def test_decisions_line_up_with_the_record(runs):
    for name, head, field in (("walls", "categorical", "probs"), ("q", "query", "candidate_q")):
        for rec in load_records([runs[name]]):
            d = D.decisions_over_time(rec)
            n, steps = len(rec["decisions"]["step"]), rec["steps"]
            assert d["head"] == head and len(d["step"]) == n == int(steps["decision"].sum())
            np.testing.assert_array_equal(d["step"], np.flatnonzero(steps["decision"]))
            np.testing.assert_array_equal(d["action"], steps["action"][steps["decision"]])
            np.testing.assert_array_equal(d["value"], rec["decisions"]["value"])
            np.testing.assert_array_equal(d[field], rec["decisions"][field])
            assert d["reward"].shape == (rec["attrs"]["length"],)
            assert d["reward"].sum() == pytest.approx(rec["attrs"]["return"])
            if head == "categorical":
                np.testing.assert_allclose(d["probs"].sum(1), 1, atol=1e-5)
                np.testing.assert_allclose(d["log_prob"], np.log(d["probs"][np.arange(n), d["action"]] + 1e-12),
                                           atol=1e-5)


# --- the CLI ----------------------------------------------------------------------------------------
def test_cli_analyse_json_and_provenance(runs, tmp_path, capsys):
    from hvc_core.cli import main
    run = runs["walls"]
    recs = load_records([run])
    assert main(["analyse", "transitions", str(run), "--json", "--out", str(tmp_path / "t")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["transitions"] == sum(int(r["steps"]["decision"].sum()) - 1 for r in recs)
    assert sum(u["share"] for u in out["usage"]) == pytest.approx(1.0)
    prov = out["provenance"]
    assert prov["episodes"] == 2 and len(prov["runs"]) == 1
    row = prov["runs"][0]
    assert row["config_sha256"] == hashlib.sha256((run / "config.json").read_bytes()).hexdigest()
    assert row["checkpoint_sha256"] == [recs[0]["attrs"]["checkpoint_sha256"]]
    assert sorted(row["seeds"]) == sorted(r["attrs"]["seed"] for r in recs)
    assert json.loads((tmp_path / "t" / "summary.json").read_text()) == out
    assert (tmp_path / "t" / "transitions.png").is_file()
    assert main(["analyse", "saliency", str(run), "--json", "--out", str(tmp_path / "s")]) == 0
    sal = json.loads(capsys.readouterr().out)
    assert sal["method"] == "gradient" and sal["clip"] == sal["norm"] > 0
    assert all(r["rebuild_log_prob_error"] < 1e-4 for r in sal["records"])
    assert len(list((tmp_path / "s").glob("saliency_*.mp4"))) == 2


def test_cli_bad_input_is_one_clear_line(runs, tmp_path, capsys):
    from hvc_core.cli import main
    (tmp_path / "empty").mkdir()
    mixed = [str(load_records([runs["walls"]])[0]["path"]), str(load_records([runs["q"]])[0]["path"])]
    cases = [(["analyse", "curvature", str(runs["walls"])], "unknown analysis 'curvature'"),
             (["analyse", "decisions", str(tmp_path / "empty")], "no evaluation records"),
             (["analyse", "saliency", *mixed], "recorded with checkpoint"),
             (["analyse", "saliency", str(runs["walls"]), "--method", "guess"], "--method guess"),
             (["analyse", "query_keys", str(runs["walls"])], "no recorded queries")]
    for argv, msg in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("hvc: error: ") and msg in err[0], (argv, err)
