"""Compare: approaches (fragments, switching, steerable, …) learning curves, mean ± standard
error over seeds (Fig. 6), and final performance as IQM with stratified bootstrap 95 % CIs."""
import altair as alt
import streamlit as st

from analyses.catalog import stamp, sweep_folders
from analyses.comparison import curves, final_scores, iqm_table, run_table, sweep_groups

st.title("Compare")
sweeps = sweep_folders(st.session_state["runs_dir"])
if not sweeps:
    st.info("No sweeps yet: `hvc sweep analyses/sweeps/approaches_go_to_target.yaml`.")
    st.stop()
name = st.selectbox("sweep", list(sweeps))


@st.cache_data(max_entries=16, persist="disk")
def compute(folder: str, key: tuple):
    g = sweep_groups(folder)
    return curves(g, "episode_return", "learner_steps"), iqm_table(final_scores(g)), run_table(folder)


df, iqm, runs = compute(str(sweeps[name]), stamp(sweeps[name] / "index.json"))
if df.empty:
    st.warning("The sweep's runs have no metrics yet.")
    st.stop()
df["lo"], df["hi"] = df["mean"] - df["se"], df["mean"] + df["se"]
st.altair_chart(alt.Chart(df).mark_area(opacity=0.2).encode(x="learner_steps:Q", y="lo:Q", y2="hi:Q", color="group:N")
                + alt.Chart(df).mark_line().encode(x="learner_steps:Q", y=alt.Y("mean:Q", title="episode return"),
                                                   color="group:N"), width="stretch")
st.subheader("final episode return: IQM over seeds, 95 % stratified bootstrap CI (rliable)")
st.dataframe(iqm, hide_index=True)
st.subheader("runs, seed by seed (pending: not run yet)")
st.dataframe(runs, hide_index=True)
