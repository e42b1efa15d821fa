"""hvc dashboard: `hvc app` (or `streamlit run app/main.py -- --runs DIR`)."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import streamlit as st

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import hvc_core  # noqa: E402,F401  (GL backend before mujoco)


def runs_dir() -> Path:
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--runs", default=os.environ.get("HVC_RUNS_DIR", str(REPO / "runs")))
    args, _ = parser.parse_known_args(sys.argv[1:])
    return Path(args.runs).resolve()


st.set_page_config(page_title="hvc", layout="wide")
st.session_state["runs_dir"] = str(runs_dir())
views = Path(__file__).resolve().parent / "views"
page = st.navigation([st.Page(str(views / "runs.py"), title="Runs", icon=":material/monitoring:", default=True),
                      st.Page(str(views / "skills.py"), title="Skills", icon=":material/directions_run:",
                              url_path="skills"),
                      st.Page(str(views / "tasks.py"), title="Tasks", icon=":material/flag:", url_path="tasks"),
                      st.Page(str(views / "episodes.py"), title="Episodes", icon=":material/movie:", url_path="episodes"),
                      st.Page(str(views / "saliency.py"), title="Saliency", icon=":material/visibility:",
                              url_path="saliency"),
                      st.Page(str(views / "transitions.py"), title="Transitions", icon=":material/grid_on:",
                              url_path="transitions"),
                      st.Page(str(views / "query_keys.py"), title="Query keys", icon=":material/scatter_plot:",
                              url_path="query_keys"),
                      st.Page(str(views / "ablations.py"), title="Ablations", icon=":material/tune:",
                              url_path="ablations"),
                      st.Page(str(views / "compare.py"), title="Compare", icon=":material/compare:", url_path="compare"),
                      st.Page(str(views / "view3d.py"), title="3-D", icon=":material/view_in_ar:", url_path="view3d")])
_shown = Path(st.session_state["runs_dir"])
try:  # inside the checkout: shown relative to it
    _shown = _shown.relative_to(REPO)
except ValueError:
    pass
st.sidebar.caption(f"runs folder: `{_shown}`")
page.run()
