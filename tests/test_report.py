"""hvc report: every section is there with its figures or tables, the tables are written as
CSV and LaTeX, and the PDF opens with a page (or more) per section."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from analyses.report import build_report, latex_table

CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    from analyses.sweep import sweep
    from hvc_core.highlevel.config import preset_config
    from hvc_core.highlevel.evaluate import evaluate
    from hvc_core.highlevel.trainer import HLTrainer
    root = tmp_path_factory.mktemp("rep")
    cfg = preset_config("go_to_target", "fragments", steps=400, log_every=100, checkpoint_every=10_000, min_replay=4)
    tr = HLTrainer(cfg, root / "gtt", serial=True, progress=False)
    tr.train()
    tr.close()
    evaluate(root / "gtt", episodes=2, record=True, progress=False)
    cfg = preset_config("walls", "fragments", steps=150, log_every=50, checkpoint_every=10_000, min_replay=2,
                        batch_size=2)
    tr = HLTrainer(cfg, root / "walls", serial=True, progress=False)
    tr.train()
    tr.close()
    evaluate(root / "walls", episodes=1, record=True, progress=False)
    spec = root / "s.yaml"
    spec.write_text("name: tiny\ntask: go_to_target\ncontroller: fragments\nsteps: 200\nseeds: [0, 1]\n"
                    "set: {log_every: 50, checkpoint_every: 1000, min_replay: 4}\n")
    sweep(spec, out=root / "sweep", serial=True, progress=False)
    return root


@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian chromium not installed")
def test_report_sections_tables_and_pdf(folders, tmp_path):
    import pypdf
    out = tmp_path / "report.html"
    res = build_report([folders / "gtt", folders / "walls", folders / "sweep"], out, pdf=tmp_path / "report.pdf")
    text = out.read_text()
    assert res["sections"] == ["floors", "run-gtt", "episodes-gtt", "run-walls", "episodes-walls", "sweep-tiny",
                               "findings", "configs"]
    sections = re.findall(r'<section id="([^"]+)">(.*?)</section>', text, flags=re.S)
    assert [s for s, _ in sections] == res["sections"]
    content = dict(sections)
    assert content["run-gtt"].count("<img") == 2 and content["sweep-tiny"].count("<img") == 2
    # the analyses' figures of a go-to-target fragments agent: decisions and transitions (no
    # frames or depth on go-to-target, so no saliency or 3-D), and no analysis failed
    assert "decisions over time" in content["episodes-gtt"] and "transition density" in content["episodes-gtt"]
    assert content["episodes-gtt"].count("<img") == 2 and "_html:" not in content["episodes-gtt"]
    walls = content["episodes-walls"]  # a vision agent: saliency and the 3-D view too
    assert "saliency" in walls and "3-D" in walls and walls.count("<img") == 4 and "_html:" not in walls
    assert "<table" in content["floors"] and "<table" in content["episodes-gtt"] and "<pre>" in content["configs"]
    assert "http://" not in text and "https://" not in text and "<script" not in text  # self-contained
    for name in res["tables"]:
        assert (Path(res["tables_dir"]) / f"{name}.csv").is_file()
        tex = (Path(res["tables_dir"]) / f"{name}.tex").read_text()
        assert "\\toprule" in tex and "\\bottomrule" in tex
    pdf = pypdf.PdfReader(tmp_path / "report.pdf")
    assert len(pdf.pages) >= len(res["sections"])
    assert "Sweep tiny" in "".join(p.extract_text() for p in pdf.pages)


def test_findings_say_holds_does_not_hold_or_not_measured(folders):
    from analyses.findings import findings
    rows = findings([folders / "gtt"], [folders / "sweep"])
    assert [r["status"] in ("holds", "does not hold", "not measured") for r in rows] == [True] * 4
    assert rows[0]["status"] == "not measured"  # the tiny sweep has no controller grid
    assert rows[2]["status"] == "not measured"  # no query agent here
    within = rows[3]
    if within["status"] != "not measured":
        assert 0.0 <= within["within_clip_share"] <= 1.0 and 0.0 < within["uniform_share"] < 1.0


def test_within_clip_share_on_a_known_sequence():
    from analyses.findings import within_clip
    lib = {"fragments": [{"id": i, "clip": c, "index": j} for i, (c, j) in
                         enumerate([("a", 0), ("a", 1), ("a", 2), ("b", 0)])]}
    rec = {"attrs": {"controller": "fragments"},
           "steps": {"action": [0, 1, 2, 0, 1, 2, 3] * 4, "decision": [1] * 28}}
    r = within_clip([rec], lib)
    # 27 transitions: per lap 0→1, 1→2 (in a), 2→0 (in a), 0→1 …; 2→3 and 3→0 leave the clip
    assert r["transitions"] == 27 and abs(r["uniform_share"] - (0.75 ** 2 + 0.25 ** 2)) < 1e-12
    assert abs(r["within_clip_share"] - 20 / 27) < 1e-12 and r["status"] == "holds"


def test_latex_table_escapes_and_formats():
    import pandas as pd
    tex = latex_table(pd.DataFrame({"task_name": ["go_to_target"], "mean": [0.12345]}), "a 95% CI")
    assert "task\\_name & mean \\\\" in tex and "go\\_to\\_target & 0.123 \\\\" in tex and "95\\% CI" in tex
