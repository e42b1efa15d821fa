"""Transitions: the fragment-to-fragment transition density of a run's recorded episodes,
grouped by clip and ordered by time in clip (appendix Fig. A.5), and per-clip usage."""
import altair as alt
import numpy as np
import pandas as pd
import streamlit as st

from analyses.catalog import recorded_runs, stamp
from analyses.episodes import episode_index

st.title("Transitions")
runs = {n: f for n, f in recorded_runs(st.session_state["runs_dir"]).items()
        if (rows := episode_index(f)) and rows[0]["controller"] in ("fragments", "query")}
if not runs:
    st.info("Transitions need recorded episodes of a fragments or query agent: `hvc eval-hl <run> --record`.")
    st.stop()
run = st.selectbox("run", list(runs))


@st.cache_data(max_entries=8, persist="disk")
def density(folder: str, key: tuple):
    from analyses.records_io import library_of, load_records
    from analyses.transitions import transition_density, usage_table
    recs = load_records([folder])
    lib = library_of(recs[0])
    d = transition_density(recs, lib)
    frags = lib["fragments"]
    labels = [f"{frags[p]['clip']}:{frags[p]['index']}" for p in d["order"]]
    return d["density"], labels, d["transitions"], usage_table(recs, lib)


dens, labels, n, usage = density(str(runs[run]), stamp(runs[run] / "episodes"))
st.caption(f"{n} transitions between consecutive decisions; rows and columns: fragments by clip, then time in clip")
i, j = np.nonzero(dens)
df = pd.DataFrame({"from": [labels[a] for a in i], "to": [labels[b] for b in j], "density": dens[i, j]})
st.altair_chart(alt.Chart(df).mark_rect().encode(
    x=alt.X("to:N", sort=labels, axis=alt.Axis(labels=False, ticks=False)),
    y=alt.Y("from:N", sort=labels, axis=alt.Axis(labels=False, ticks=False)),
    color=alt.Color("density:Q", scale=alt.Scale(scheme="magma")), tooltip=["from", "to", "density"]),
    width="stretch")
st.subheader("fragment usage per clip")
st.dataframe(pd.DataFrame(usage), hide_index=True)
