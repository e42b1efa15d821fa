"""Query keys: PCA of the query head's actions, the fragment keys and the selected keys in one
projection (appendix Fig. A.3), and how many fragments were ever selected."""
import altair as alt
import numpy as np
import pandas as pd
import streamlit as st

from analyses.catalog import recorded_runs, stamp
from analyses.episodes import episode_index

st.title("Query keys")
runs = {n: f for n, f in recorded_runs(st.session_state["runs_dir"]).items()
        if (rows := episode_index(f)) and rows[0]["controller"] == "query"}
if not runs:
    st.info("No recorded episodes of a query-head agent: `hvc train-hl --controller query …`, then "
            "`hvc eval-hl <run> --record`.")
    st.stop()
run = st.selectbox("run", list(runs))


@st.cache_data(max_entries=8, persist="disk")
def project(folder: str, key: tuple):
    from analyses import query_keys as Q
    from analyses.records_io import checkpoint_of, library_of, load_records
    recs = load_records([folder])
    lib = library_of(recs[0])
    mean, std = Q.key_stats(checkpoint_of(recs[0]))
    return Q.query_keys(recs, lib, mean, std)


r = project(str(runs[run]), stamp(runs[run] / "episodes"))
st.metric("fragments ever selected", r["fragments_selected"])
parts = [pd.DataFrame(r["keys_2d"], columns=["pc1", "pc2"]).assign(kind="fragment key")]
parts += [pd.DataFrame(np.concatenate(r["queries_2d"]), columns=["pc1", "pc2"]).assign(kind="query")]
parts += [pd.DataFrame(np.concatenate(r["selected_2d"]), columns=["pc1", "pc2"]).assign(kind="selected key")]
st.altair_chart(alt.Chart(pd.concat(parts)).mark_circle(size=30, opacity=0.6).encode(
    x="pc1:Q", y="pc2:Q", color="kind:N"), width="stretch")
