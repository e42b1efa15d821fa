"""The workbench pages (Episodes, Saliency, Transitions, Query keys, Ablations, Compare, 3-D)
in Streamlit's AppTest over a runs folder holding tiny recorded agents and a sweep: each
opens without an exception and shows its chart, image or video; heavy work only on request.
Transitions: the chosen switch's reference poses, chosen by a clicked cell or by hand."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory):
    from analyses.sweep import sweep
    from hvc_core.highlevel.config import preset_config
    from hvc_core.highlevel.evaluate import evaluate
    from hvc_core.highlevel.trainer import HLTrainer
    root = tmp_path_factory.mktemp("wb")
    for name, task, ctrl in (("walls-frag", "walls", "fragments"), ("gtt-query", "go_to_target", "query")):
        cfg = preset_config(task, ctrl, steps=120, log_every=40, checkpoint_every=10_000, min_replay=2, batch_size=2)
        tr = HLTrainer(cfg, root / name, serial=True, progress=False)
        tr.train()
        tr.close()
        evaluate(root / name, episodes=1, record=True, progress=False)
    spec = root / "s.yaml"
    spec.write_text("name: tiny\ntask: go_to_target\ncontroller: fragments\nsteps: 120\nseeds: [0, 1]\n"
                    "grid: {controller: [fragments, steerable]}\n"
                    "set: {log_every: 40, checkpoint_every: 1000, min_replay: 2, batch_size: 2}\n")
    sweep(spec, out=root / "sweeps" / "tiny", serial=True, progress=False)
    return root


def _app(runs_dir, page):
    from streamlit.testing.v1 import AppTest
    os.environ["HVC_RUNS_DIR"] = str(runs_dir)
    at = AppTest.from_file(str(REPO / "app" / "main.py"), default_timeout=300)
    at.switch_page(f"views/{page}.py")
    at.run()
    assert not at.exception, at.exception
    return at


def _charts(at):
    return len(at.get("arrow_vega_lite_chart")) + len(at.get("vega_lite_chart"))


def test_episodes_page(runs_dir):
    at = _app(runs_dir, "episodes")
    assert at.title[0].value == "Episodes" and _charts(at) >= 1
    assert {"walls-frag", "gtt-query"} <= set(at.selectbox[0].options)
    at.button[0].click().run()
    assert not at.exception and len(at.get("video")) == 1


def test_saliency_page_computes_on_request(runs_dir):
    at = _app(runs_dir, "saliency")
    assert at.title[0].value == "Saliency" and len(at.get("image")) == 0  # nothing computed yet
    options = at.selectbox[0].options
    assert "walls-frag" in options and "gtt-query" not in options  # vision runs only (and shipped ones)
    at.selectbox[0].set_value("walls-frag").run()
    at.button[0].click().run()
    assert not at.exception and len(at.get("image")) >= 1


def test_transitions_query_keys_ablations_compare_pages(runs_dir):
    at = _app(runs_dir, "transitions")
    assert _charts(at) >= 1 and len(at.dataframe) == 1
    _shows_reference_poses(at)
    at = _app(runs_dir, "query_keys")
    assert _charts(at) >= 1 and at.metric[0].value.endswith("/61")
    at = _app(runs_dir, "ablations")
    assert _charts(at) >= 1 and set(at.dataframe[0].value["group"]) == {"fragments", "steerable"}
    runs = at.dataframe[1].value  # every run of the index, seed by seed
    assert sorted(zip(runs["group"], runs["seed"])) == [("fragments", 0), ("fragments", 1), ("steerable", 0),
                                                        ("steerable", 1)]
    from analyses.comparison import run_rows
    logged = {(r["group"], r["seed"]): r["env_steps"] for r in run_rows(runs_dir / "sweeps" / "tiny")}
    assert set(runs["status"]) == {"finished"}
    assert {(g, s): e for g, s, e in zip(runs["group"], runs["seed"], runs["env_steps"])} == logged
    at = _app(runs_dir, "compare")
    assert _charts(at) >= 1 and set(at.dataframe[0].value["group"]) == {"fragments", "steerable"}
    assert len(at.dataframe[1].value) == 4


def _shows_reference_poses(at):
    """The Transitions page's chosen switch (its number inputs): the source's end pose
    beside the dest's start pose, with their captions."""
    run = at.selectbox[0].value
    source, dest = at.number_input(key=f"switch_source_{run}").value, at.number_input(key=f"switch_dest_{run}").value
    captions = [c for img in at.get("image") for c in img.captions]
    assert len(captions) == 2, captions
    assert captions[0].startswith(f"source {source} end pose: clip "), captions
    assert captions[1].startswith(f"dest {dest} start pose: clip "), captions
    return source, dest


def test_transitions_page_picks_fragments_by_hand(runs_dir):
    """The number inputs still choose the pair by hand: the poses follow them."""
    at = _app(runs_dir, "transitions")
    run = at.selectbox[0].value
    at.number_input(key=f"switch_source_{run}").set_value(4).run()
    at.number_input(key=f"switch_dest_{run}").set_value(5).run()
    assert not at.exception, at.exception
    assert _shows_reference_poses(at) == (4, 5)


def test_3d_page_renders_on_request(runs_dir):
    at = _app(runs_dir, "view3d")
    assert len(at.get("image")) == 0
    at.button[0].click().run()
    assert not at.exception and len(at.get("image")) == 1


def test_pages_with_empty_runs_folder_show_what_ships_or_what_to_do(tmp_path):
    """With an empty runs folder, a page shows the shipped agents' episodes (a table, a
    chart or its button) or, with nothing shipped of its kind, says what to run."""
    from analyses.catalog import recorded_runs
    shipped = recorded_runs(tmp_path)
    assert {"shipped/go_to_target-fragments", "shipped/walls-fragments"} <= set(shipped)
    for page in ("episodes", "saliency", "transitions", "query_keys", "ablations", "compare", "view3d"):
        at = _app(tmp_path, page)
        shows = _charts(at) + len(at.dataframe) + len(at.button)
        assert len(at.info) >= 1 or shows >= 1, page
        if page in ("episodes", "saliency", "transitions", "view3d"):
            assert shows >= 1 and at.selectbox[0].options[0].startswith("shipped/"), page


def test_transitions_page_follows_a_clicked_cell(runs_dir, monkeypatch):
    """A click on a heatmap cell (AppTest cannot click a chart: the page's reading of the
    chart event, `selected_transition`, stands in) sets both number inputs and the poses;
    the inputs then still change by hand, until another cell is clicked."""
    from analyses import switches
    picked = {"pair": None}
    monkeypatch.setattr(switches, "selected_transition", lambda event, param="transition": picked["pair"])
    at = _app(runs_dir, "transitions")
    run = at.selectbox[0].value
    _shows_reference_poses(at)  # the default pair
    picked["pair"] = (7, 8)
    at.run()
    assert not at.exception and _shows_reference_poses(at) == (7, 8)
    at.number_input(key=f"switch_source_{run}").set_value(2).run()  # by hand, the same cell still picked
    assert not at.exception and _shows_reference_poses(at) == (2, 8)
    picked["pair"] = None  # cleared (double click), then the same cell again
    at.run()
    assert _shows_reference_poses(at) == (2, 8)
    picked["pair"] = (7, 8)
    at.run()
    assert _shows_reference_poses(at) == (7, 8)
