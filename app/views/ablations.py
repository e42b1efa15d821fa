"""Ablations: learning curves of a sweep's configurations (fragment length, fragment count,
redundant vs extraneous behaviours; appendix Fig. A.4), mean ± standard error over seeds."""
import altair as alt
import streamlit as st

from analyses.catalog import stamp, sweep_folders
from analyses.comparison import curves, final_scores, iqm_table, run_table, sweep_groups

st.title("Ablations")
sweeps = sweep_folders(st.session_state["runs_dir"])
if not sweeps:
    st.info("No sweeps yet: `hvc sweep analyses/sweeps/fragment_length.yaml` (specs in analyses/sweeps/).")
    st.stop()
name = st.selectbox("sweep", list(sweeps))
x = st.radio("x-axis", ["learner_steps", "env_steps"], horizontal=True)
metric = st.selectbox("metric", ["episode_return", "task_measure", "episode_length"])


@st.cache_data(max_entries=16, persist="disk")
def table(folder: str, metric: str, x: str, key: tuple):
    return curves(sweep_groups(folder), metric, x)


df = table(str(sweeps[name]), metric, x, stamp(sweeps[name] / "index.json"))
if df.empty:
    st.warning("The sweep's runs have no metrics yet.")
    st.stop()
df["lo"], df["hi"] = df["mean"] - df["se"], df["mean"] + df["se"]
band = alt.Chart(df).mark_area(opacity=0.2).encode(x=f"{x}:Q", y="lo:Q", y2="hi:Q", color="group:N")
line = alt.Chart(df).mark_line().encode(x=f"{x}:Q", y=alt.Y("mean:Q", title=metric), color="group:N")
st.altair_chart(band + line, width="stretch")


@st.cache_data(max_entries=16, persist="disk")
def finals(folder: str, metric: str, key: tuple):
    return iqm_table(final_scores(sweep_groups(folder), metric)), run_table(folder, metric)


iqm, runs = finals(str(sweeps[name]), metric, stamp(sweeps[name] / "index.json"))
st.subheader(f"final {metric} (mean of the last three logged windows): IQM over seeds, 95 % bootstrap CI")
st.dataframe(iqm, hide_index=True)
st.subheader("runs, seed by seed (pending: not run yet)")
st.dataframe(runs, hide_index=True)
