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
                      st.Page(str(views / "tasks.py"), title="Tasks", icon=":material/flag:", url_path="tasks")])
st.sidebar.caption(f"runs folder: `{st.session_state['runs_dir']}`")
page.run()
