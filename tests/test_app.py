"""Dashboard: Streamlit AppTest for each page, and end to end in headless Chromium."""
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hvc_core.skills.learner import LearnerConfig
from hvc_core.skills.build import SkillConfig
from hvc_core.skills.tracker import SkillTrainer
from hvc_core.training.system import SystemConfig

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for name, seed in (("skill-a", 0), ("skill-b", 1)):
        cfg = SkillConfig(clip="09_04", steps=300, eval_every=150, checkpoint_every=300, log_every=50,
                          eval_episodes=2, seed=seed,
                          learner=LearnerConfig(hidden=(32, 32), pretrain_steps=20, pretrain_episodes=1, batch_size=4),
                          system=SystemConfig(min_replay=4, replay_capacity=100))
        tr = SkillTrainer(cfg, root / name, serial=True, progress=False)
        tr.train()
        tr.close()
    # a run being written: config present, metrics with a torn last line
    live = root / "live"
    live.mkdir()
    (live / "config.json").write_text('{"kind": "skill", "clip": "77_02", "controller": "clip"}')
    (live / "metrics.jsonl").write_text('{"learner_steps": 10, "reward_mean": 0.1}\n{"learner_steps": 20, "rew')
    return root


def _apptest(runs_dir):
    from streamlit.testing.v1 import AppTest
    os.environ["HVC_RUNS_DIR"] = str(runs_dir)
    return AppTest.from_file(str(REPO / "app" / "main.py"), default_timeout=240)


def test_runs_page_apptest(runs_dir):
    at = _apptest(runs_dir)
    at.run()
    assert not at.exception
    assert at.title[0].value == "Runs"
    assert len(at.get("arrow_vega_lite_chart")) >= 1 or len(at.get("vega_lite_chart")) >= 1
    names = at.multiselect[0].options
    assert {"skill-a", "skill-b", "live"} <= set(names)
    at.multiselect[0].set_value(["skill-a", "skill-b", "live"]).run()
    assert not at.exception


def test_skills_page_apptest(runs_dir):
    at = _apptest(runs_dir)
    at.switch_page("views/skills.py")
    at.run()
    assert not at.exception
    assert at.title[0].value == "Skills"
    labels = [m.label for m in at.metric]
    assert "retarget fit error (mean / max)" in labels and "steps tracked" in labels
    assert any(o.startswith("runs/skill-") for o in at.selectbox[0].options)


def test_run_paths_cannot_leave_runs(runs_dir):
    from analyses.runs import PathOutsideRuns, safe_run_path
    assert safe_run_path(runs_dir, "skill-a") == (runs_dir / "skill-a").resolve()
    for bad in ("../", "../../etc", "/etc", "skill-a/../../x"):
        with pytest.raises(PathOutsideRuns):
            safe_run_path(runs_dir, bad)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian chromium not installed")
def test_pages_in_headless_chromium(runs_dir):
    from playwright.sync_api import sync_playwright
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "hvc_core", "app", "--port", str(port), "--runs", str(runs_dir)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                time.sleep(0.5)
        # bound to localhost only: the kernel's table of listening TCP sockets
        listening = set()
        for table in ("/proc/net/tcp", "/proc/net/tcp6"):
            if Path(table).exists():
                for line in Path(table).read_text().splitlines()[1:]:
                    local, state = line.split()[1], line.split()[3]
                    addr, p = local.rsplit(":", 1)
                    if state == "0A" and int(p, 16) == port:
                        listening.add(addr)
        assert listening == {"0100007F"}, listening
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=[
                "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync"])
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{port}/")
            page.wait_for_selector("[data-testid='stVegaLiteChart']", timeout=120_000)
            assert page.locator("[data-testid='stException']").count() == 0
            assert page.get_by_text("Page not found").count() == 0
            assert "Runs" in page.locator("h1").first.inner_text()
            page.goto(f"http://127.0.0.1:{port}/skills")
            page.wait_for_selector("video", timeout=180_000)
            page.wait_for_selector("[data-testid='stVegaLiteChart']", timeout=60_000)
            assert page.locator("video").count() == 2
            assert page.locator("[data-testid='stException']").count() == 0
            assert page.get_by_text("Page not found").count() == 0
            page.screenshot(path=str(runs_dir / "skills.png"))
            page.goto(f"http://127.0.0.1:{port}/tasks")
            page.wait_for_selector("[data-testid='stVegaLiteChart']", timeout=120_000)
            assert page.locator("[data-testid='stException']").count() == 0
            assert "Tasks" in page.locator("h1").first.inner_text()
            # the workbench pages: each opens with no exception and shows a chart, an image, a
            # video, a table or (with nothing of its kind to show) what to run to get it
            shown = ("[data-testid='stVegaLiteChart'], [data-testid='stImage'], video, "
                     "[data-testid='stDataFrame'], [data-testid='stAlert'], [data-testid='stButton']")
            for url, title in (("episodes", "Episodes"), ("saliency", "Saliency"), ("transitions", "Transitions"),
                               ("query_keys", "Query keys"), ("ablations", "Ablations"), ("compare", "Compare"),
                               ("view3d", "3-D")):
                page.goto(f"http://127.0.0.1:{port}/{url}")
                page.wait_for_selector(shown, timeout=120_000)
                assert page.locator("[data-testid='stException']").count() == 0, url
                assert page.get_by_text("Page not found").count() == 0, url
                assert title in page.locator("h1").first.inner_text(), url
                page.screenshot(path=str(runs_dir / f"{url}.png"))
            browser.close()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    # the server went with it: nothing listens on the port any more
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1).close()


def test_tasks_page_apptest(runs_dir):
    """The Tasks page lists the five tasks and, from the shipped floors table, a chart."""
    at = _apptest(runs_dir)
    at.switch_page("views/tasks.py")
    at.run()
    assert not at.exception
    assert at.title[0].value == "Tasks"
    tasks = at.dataframe[0].value
    assert list(tasks["task"]) == ["go_to_target", "walls", "gaps", "forage", "heterogeneous_forage"]
    from analyses.tasks import FLOORS
    assert FLOORS.is_file()  # shipped
    assert len(at.get("arrow_vega_lite_chart")) >= 1 or len(at.get("vega_lite_chart")) >= 1
