"""Screenshots of every dashboard page in headless Chromium (Playwright with Debian's
/usr/bin/chromium): `python -m analyses.screenshots --runs runs --out docs/screenshots`.
Pages with heavy work on request (Episodes' video, Saliency, 3-D) get their button pressed
first, so the shot shows the result. Each page's first view is timed, from the request to
its chart, image or table shown with the app idle (before any button is pressed)."""
from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time
from pathlib import Path

PAGES = (("", "runs", None), ("skills", "skills", None), ("tasks", "tasks", None),
         ("episodes", "episodes", "render the episode's video"), ("saliency", "saliency", "compute saliency maps"),
         ("transitions", "transitions", None), ("query_keys", "query_keys", None), ("ablations", "ablations", None),
         ("compare", "compare", None), ("view3d", "3d", "render in 3-D"))
SHOWN = ("[data-testid='stVegaLiteChart'], [data-testid='stImage'], video, [data-testid='stDataFrame'], "
         "[data-testid='stAlert']")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


IDLE = "() => document.querySelector(\"[data-testid='stStatusWidgetRunningIcon']\") === null"


def take(runs: str | Path, out: str | Path, chromium: str = "/usr/bin/chromium") -> list[tuple[Path, float]]:
    """(screenshot, seconds to the page's first view) for every page."""
    from playwright.sync_api import sync_playwright
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "hvc_core", "app", "--port", str(port), "--runs", str(runs)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    shots = []
    try:
        for _ in range(120):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                time.sleep(0.5)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 1000})
            for url, name, button in PAGES:
                t0 = time.perf_counter()
                page.goto(f"http://127.0.0.1:{port}/{url}")
                page.wait_for_selector(SHOWN + (", [data-testid='stButton']" if button else ""), timeout=180_000)
                page.wait_for_function(IDLE, timeout=180_000)
                first_view = time.perf_counter() - t0
                if button and page.get_by_role("button", name=button).count():
                    page.get_by_role("button", name=button).click()
                    page.wait_for_selector("video, [data-testid='stImage']", timeout=300_000)
                time.sleep(1.0)
                if page.locator("[data-testid='stException']").count():
                    raise RuntimeError(f"page {name}: an exception is shown")
                path = out / f"{name}.png"
                page.screenshot(path=str(path), full_page=True)
                shots.append((path, first_view))
            browser.close()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    return shots


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="runs")
    ap.add_argument("--out", default="docs/screenshots")
    args = ap.parse_args()
    for path, seconds in take(args.runs, args.out):
        print(f"{path}  first view {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
