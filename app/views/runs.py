"""Runs: every run in the runs folder, its config, and any metric against learner steps,
several runs overlaid."""
import altair as alt
import streamlit as st

from analyses.runs import list_runs, metric_names, overlay, run_metrics, safe_run_path

st.title("Runs")
root = st.session_state["runs_dir"]
runs = list_runs(root)
if not runs:
    st.info(f"No runs in {root} yet. Start one with `hvc train-ll --clip 09_04 --run runs/my-run`.")
    st.stop()

st.dataframe([{k: r[k] for k in ("name", "kind", "controller", "clip")} for r in runs], hide_index=True)
names = [r["name"] for r in runs]
chosen = st.multiselect("runs", names, default=names[:1])
if not chosen:
    st.stop()
metrics = sorted({m for n in chosen for m in metric_names(run_metrics(safe_run_path(root, n)))})
if not metrics:
    st.warning("These runs have no metrics yet.")
    st.stop()
default = [m for m in ("reward_mean", "fraction_tracked", "eval_fraction_tracked", "episode_return", "task_measure")
           if m in metrics] or metrics[:1]
for metric in st.multiselect("metrics (x-axis: learner steps = transitions processed)", metrics, default=default):
    data = overlay(root, chosen, metric)
    chart = alt.Chart(data).mark_line(point=len(data) < 60).encode(
        x=alt.X("learner_steps:Q", title="learner steps"), y=alt.Y("value:Q", title=metric), color="run:N")
    st.altair_chart(chart, width="stretch")

with st.expander("config"):
    for n in chosen:
        st.caption(n)
        st.json(next(r["config"] for r in runs if r["name"] == n), expanded=False)
