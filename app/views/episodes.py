"""Episodes: a recorded episode's video (third-person | egocentric), the fragments it chose
over time with its reward events, and the high level's decisions (value, entropy)."""
import altair as alt
import pandas as pd
import streamlit as st

from analyses.catalog import recorded_runs, stamp
from analyses.decisions import decisions_over_time
from analyses.episodes import episode_index, episode_video

st.title("Episodes")
runs = recorded_runs(st.session_state["runs_dir"])
if not runs:
    st.info("No recorded episodes: `hvc eval-hl <run> --record`, or `make demo`.")
    st.stop()
run = st.selectbox("run", list(runs))
index = pd.DataFrame(episode_index(runs[run]))
st.dataframe(index.drop(columns=["path"]), hide_index=True)
ep = st.selectbox("episode", list(index["file"]))
path = index.loc[index["file"] == ep, "path"].iloc[0]


@st.cache_data(max_entries=16, persist="disk")
def load(p: str, key: tuple):
    from hvc_core.runs.records import read_record
    rec = read_record(p)
    d = decisions_over_time(rec)
    timeline = None
    if rec["attrs"]["controller"] in ("fragments", "query"):
        from analyses.records_io import library_of
        from analyses.transitions import fragment_timeseries
        timeline = fragment_timeseries(rec, library_of(rec))
    return rec["attrs"], d, timeline


attrs, d, timeline = load(path, stamp(path))
c = st.columns(3)
c[0].metric("return", f"{attrs['return']:.2f}")
c[1].metric("length (control steps)", attrs["length"])
c[2].metric(attrs["measure_name"], f"{attrs['measure']:.2f}")
rewards = pd.DataFrame({"step": range(len(d["reward"])), "reward": d["reward"]})
events = rewards[rewards.reward != 0]
if timeline is not None:
    st.subheader("fragments chosen (clip, phase) and reward events")
    tl = pd.DataFrame({"step": timeline["step"], "clip": timeline["clip"], "phase": timeline["phase"],
                       "fragment": timeline["fragment"]})
    chart = alt.Chart(tl).mark_point(filled=True).encode(x="step:Q", y=alt.Y("phase:Q", title="phase in clip"),
                                                         color="clip:N", tooltip=["fragment", "clip", "phase"])
    if len(events):
        chart = chart + alt.Chart(events).mark_rule(color="black", opacity=0.3).encode(x="step:Q")
    st.altair_chart(chart, width="stretch")
st.subheader("decisions over time")
dec = pd.DataFrame({"step": d["step"], "value": d["value"], "entropy": d["entropy"]}).melt(
    "step", var_name="quantity", value_name="amount")
st.altair_chart(alt.Chart(dec).mark_line(point=True).encode(x="step:Q", y="amount:Q", color="quantity:N"),
                width="stretch")


@st.cache_data(show_spinner="rendering the episode …", max_entries=8, persist="disk")
def video(p: str, key: tuple) -> bytes:
    from hvc_core.runs.records import read_record
    return episode_video(read_record(p), every=2)


if st.button("render the episode's video"):
    st.video(video(path, stamp(path)))
