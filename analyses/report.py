"""`hvc report <run or sweep folders…> --out report.html [--pdf report.pdf]`: one
self-contained HTML file (figures embedded as PNG, no web fonts or scripts) with a section
per analysis, the agents', tasks' and skills' tables and each run's config; every table
also as CSV and LaTeX (booktabs) beside it; the PDF is the same HTML printed by headless
Chromium (backgrounds on), each section starting on a new page.

Sections are built from what the given folders hold: high-level runs (metrics, recorded
episodes), sweep folders (an `index.json` of runs), skill runs. Every figure and table
states its provenance (commit, config hash, checkpoint sha256, seeds, episodes).
"""
from __future__ import annotations

import base64
import datetime
import hashlib
import html
import io
import json
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
CSS = """
body { font-family: sans-serif; margin: 2em; color: #222; max-width: 1100px; }
h1 { border-bottom: 2px solid #444; } h2 { border-bottom: 1px solid #aaa; margin-top: 2em; }
section { page-break-before: always; break-before: page; } section:first-of-type { page-break-before: auto; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.5em 0; }
th, td { border-bottom: 1px solid #ccc; padding: 0.2em 0.6em; text-align: right; }
th { background: #eee; } td:first-child, th:first-child { text-align: left; }
.prov { color: #666; font-size: 0.8em; } pre { background: #f6f6f6; padding: 0.5em; font-size: 0.75em;
overflow-x: auto; white-space: pre-wrap; } img { max-width: 100%; }
"""


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                              timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"


def config_hash(run: Path) -> str:
    p = run / "config.json"
    return hashlib.sha256(p.read_bytes()).hexdigest()[:16] if p.is_file() else ""


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _img(src: str, caption: str) -> str:
    return f'<figure><img src="{src}" alt="{html.escape(caption)}"><figcaption>{html.escape(caption)}</figcaption></figure>'


class Report:
    """Sections of HTML, and the tables written beside the report as CSV and LaTeX."""

    def __init__(self, out: Path):
        self.out = out
        self.tables_dir = out.parent / (out.stem + "_tables")
        self.sections: list[tuple[str, str]] = []
        self.tables: list[str] = []

    def table(self, name: str, df: pd.DataFrame, caption: str) -> str:
        self.tables_dir.mkdir(parents=True, exist_ok=True)
        df.to_csv(self.tables_dir / f"{name}.csv", index=False)
        (self.tables_dir / f"{name}.tex").write_text(latex_table(df, caption))
        self.tables.append(name)
        return df.to_html(index=False, float_format=lambda v: f"{v:.3g}", border=0)

    def section(self, sid: str, title: str, body: str, provenance: str = "") -> None:
        prov = f'<p class="prov">{html.escape(provenance)}</p>' if provenance else ""
        self.sections.append((sid, f'<section id="{sid}"><h2>{html.escape(title)}</h2>{prov}{body}</section>'))

    def html(self, title: str) -> str:
        toc = "".join(f'<li><a href="#{sid}">{sid}</a></li>' for sid, _ in self.sections)
        return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
                f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>"
                f"<p class='prov'>hvc commit {commit()}, generated {datetime.date.today().isoformat()}</p>"
                f"<ul>{toc}</ul>{''.join(s for _, s in self.sections)}</body></html>")


def latex_table(df: pd.DataFrame, caption: str) -> str:
    """A booktabs table (no LaTeX package beyond booktabs)."""
    cols = list(df.columns)
    esc = lambda s: str(s).replace("_", r"\_").replace("%", r"\%").replace("&", r"\&")  # noqa: E731
    fmt = lambda v: f"{v:.3g}" if isinstance(v, (float, np.floating)) else esc(v)  # noqa: E731
    lines = [r"\begin{table}[ht]", r"\centering", r"\begin{tabular}{" + "l" + "r" * (len(cols) - 1) + "}",
             r"\toprule", " & ".join(esc(c) for c in cols) + r" \\", r"\midrule"]
    lines += [" & ".join(fmt(v) for v in row) + r" \\" for row in df.itertuples(index=False)]
    lines += [r"\bottomrule", r"\end{tabular}", rf"\caption{{{esc(caption)}}}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def classify(folder: Path) -> str:
    if (folder / "index.json").is_file():
        return "sweep"
    cfg = folder / "config.json"
    if cfg.is_file():
        return json.loads(cfg.read_text()).get("kind", "skill")
    return "unknown"


def curves_figure(runs: list[Path], metric: str, x: str, title: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from hvc_core.runs.metrics import read_metrics
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for r in runs:
        rows = [row for row in read_metrics(r / "metrics.jsonl") if metric in row and x in row]
        if rows:
            ax.plot([row[x] for row in rows], [row[metric] for row in rows], label=r.name)
    ax.set_xlabel(x.replace("_", " "))
    ax.set_ylabel(metric.replace("_", " "))
    ax.set_title(title)
    if runs:
        ax.legend(fontsize=7)
    return fig


def grouped_curves_figure(groups: dict[str, list[Path]], metric: str, x: str, title: str, bins: int = 20):
    """Mean ± standard error over the seeds of each group, on a common grid of x."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from hvc_core.runs.metrics import read_metrics
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for label, runs in groups.items():
        series = []
        for r in runs:
            rows = [row for row in read_metrics(r / "metrics.jsonl") if metric in row and x in row]
            if len(rows) >= 2:
                series.append((np.array([row[x] for row in rows], float), np.array([row[metric] for row in rows], float)))
        if not series:
            continue
        hi = min(s[0][-1] for s in series)
        grid = np.linspace(0, hi, bins)
        ys = np.array([np.interp(grid, sx, sy) for sx, sy in series])
        m = ys.mean(0)
        se = ys.std(0, ddof=1) / np.sqrt(len(ys)) if len(ys) > 1 else np.zeros_like(m)
        ax.plot(grid, m, label=f"{label} (n={len(ys)})")
        ax.fill_between(grid, m - se, m + se, alpha=0.25)
    ax.set_xlabel(x.replace("_", " "))
    ax.set_ylabel(metric.replace("_", " "))
    ax.set_title(title)
    ax.legend(fontsize=7)
    return fig


def _run_section(rep: Report, run: Path) -> None:
    cfg = json.loads((run / "config.json").read_text())
    prov = f"run {run.name}, config {config_hash(run)}, seed {cfg.get('seed')}"
    body = ""
    for x in ("learner_steps", "env_steps"):
        metric = "episode_return" if cfg.get("kind") == "highlevel" else "reward_mean"
        body += _img(_png(curves_figure([run], metric, x, f"{run.name}: {metric}")), f"{metric} against {x}")
    rep.section(f"run-{run.name}", f"Run {run.name} ({cfg.get('task', cfg.get('clip', ''))}, {cfg.get('controller')})",
                body, prov)


def _episodes_section(rep: Report, run: Path) -> None:
    from analyses.episodes import episode_index
    from hvc_core.runs.records import list_records, read_record
    recs = list_records(run)
    if not recs:
        return
    rows = episode_index(run)
    a = read_record(recs[0])["attrs"]
    df = pd.DataFrame([{k: v for k, v in r.items() if k not in ("path",)} for r in rows])
    body = rep.table(f"episodes-{run.name}", df, f"Recorded episodes of {run.name}")
    body += "".join(_hook_html(extra, run, recs) for extra in SECTION_HOOKS)
    rep.section(f"episodes-{run.name}", f"Recorded episodes: {run.name}", body,
                f"checkpoint sha256 {a.get('checkpoint_sha256', '')[:16]}, {len(recs)} episodes, seeds "
                f"{[r['seed'] for r in rows]}")


def _hook_html(hook, run: Path, recs: list[Path]) -> str:
    """An analysis' figure, or one line saying why it could not be drawn (the report goes on)."""
    from analyses.records_io import AnalysisInputError
    try:
        return hook(run, recs)
    except (AnalysisInputError, ValueError, KeyError) as e:
        return f'<p class="prov">{html.escape(hook.__name__)}: {html.escape(str(e))}</p>'


def _sweep_section(rep: Report, sweep: Path) -> None:
    index = json.loads((sweep / "index.json").read_text())
    groups: dict[str, list[Path]] = {}
    for r in index["runs"]:
        groups.setdefault(r["label"], []).append(sweep / r["folder"])
    body = ""
    for x in ("learner_steps", "env_steps"):
        body += _img(_png(grouped_curves_figure(groups, "episode_return", x, f"{index['name']}")),
                     f"episode return against {x}: mean ± standard error over seeds")
    df = pd.DataFrame([{"run": r["name"], "label": r["label"], "seed": r["seed"], "status": r["status"]}
                       for r in index["runs"]])
    body += rep.table(f"sweep-{index['name']}", df, f"Runs of sweep {index['name']}")
    rep.section(f"sweep-{index['name']}", f"Sweep {index['name']}", body,
                f"{len(index['runs'])} runs, seeds {sorted({r['seed'] for r in index['runs']})}")


def _floors_section(rep: Report) -> None:
    from analyses.tasks import floors_table
    df = floors_table()
    if df.empty:
        return
    rep.section("floors", "Random floors of every task and controller",
                rep.table("floors", df, "Random high level, 50 episodes, 95% bootstrap CI"),
                "hvc tasks floors --episodes 50 --seed 0")


def _findings_section(rep: Report, runs: list[Path], sweeps: list[Path]) -> None:
    """Whether each of the paper's findings holds on these runs (or why it is not measured)."""
    from analyses.findings import findings
    rows = findings(runs, sweeps)
    df = pd.DataFrame([{"finding": r["finding"], "status": r["status"],
                        "evidence": json.dumps({k: v for k, v in r.items() if k not in ("finding", "status")},
                                               default=float)[:400]} for r in rows])
    rep.section("findings", "The paper's findings on these runs", rep.table("findings", df, "Findings"),
                "each from the runs and sweeps of this report; not tuned to make them hold")


def _configs_section(rep: Report, runs: list[Path]) -> None:
    body = "".join(f"<h3>{html.escape(r.name)}</h3><pre>{html.escape((r / 'config.json').read_text())}</pre>"
                   for r in runs if (r / "config.json").is_file())
    if body:
        rep.section("configs", "Run configurations", body)


SECTION_HOOKS: list = []  # analyses that add to a run's recorded-episodes section: f(run, records) → HTML


def build_report(folders: list[str | Path], out: str | Path, pdf: str | Path | None = None, title: str = "hvc report") -> dict:
    """Write the report (and its tables, and the PDF if asked); returns what it holds."""
    import analyses.report_sections  # noqa: F401  (registers the analyses' figures)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rep = Report(out)
    runs, sweeps = [], []
    for f in map(Path, folders):
        kind = classify(f)
        if kind == "unknown":
            raise ValueError(f"{f}: neither a run folder (config.json) nor a sweep folder (index.json)")
        (sweeps if kind == "sweep" else runs).append(f)
    _floors_section(rep)
    for r in runs:
        _run_section(rep, r)
        _episodes_section(rep, r)
    for s in sweeps:
        _sweep_section(rep, s)
    _findings_section(rep, runs, sweeps)
    _configs_section(rep, runs)
    from hvc_core.io import atomic_path
    with atomic_path(out) as tmp:
        tmp.write_text(rep.html(title))
    result = {"html": str(out), "sections": [sid for sid, _ in rep.sections], "tables": rep.tables,
              "tables_dir": str(rep.tables_dir)}
    if pdf is not None:
        result["pdf"] = str(print_pdf(out, Path(pdf)))
    return result


def print_pdf(html_path: Path, pdf_path: Path, chromium: str = "/usr/bin/chromium") -> Path:
    """Print the HTML with headless Chromium (backgrounds on), A4."""
    from playwright.sync_api import sync_playwright
    pdf_path.parent.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=[
            "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync"])
        page = browser.new_page()
        page.goto(html_path.resolve().as_uri())
        page.pdf(path=str(pdf_path), format="A4", print_background=True,
                 margin={"top": "12mm", "bottom": "12mm", "left": "10mm", "right": "10mm"})
        browser.close()
    return pdf_path
