"""Transitions: the fragment-to-fragment transition density of a run's recorded episodes,
grouped by clip and ordered by time in clip (appendix Fig. A.5), and per-clip usage. A
clicked cell picks that switch (source → dest fragment; or pick them by number): the source's
end pose and the dest's start pose in their clips' reference motion (the two poses a cold
switch joins), and on request the switch re-simulated from the source's reference state
(video); on request too, the survival of cold switches by skill pair (analyses/switches.py)."""
import altair as alt
import numpy as np
import pandas as pd
import streamlit as st

from analyses.catalog import recorded_runs, stamp
from analyses.episodes import episode_index
from analyses.switches import selected_transition
from hvc_core.skills.fragments import load_fragments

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
    counts = d["counts"]
    top = None
    if counts.sum():  # the most frequent transition, as fragment ids
        a, b = np.unravel_index(np.argmax(counts), counts.shape)
        top = (int(d["order"][a]), int(d["order"][b]))
    from analyses.switches import resolve_library
    return (d["density"], labels, [int(p) for p in d["order"]], d["transitions"], usage_table(recs, lib), top,
            str(resolve_library(recs[0]["attrs"]["fragments"])))


dens, labels, order, n, usage, top, lib_path = density(str(runs[run]), stamp(runs[run] / "episodes"))
st.caption(f"{n} transitions between consecutive decisions; rows and columns: fragments by clip, then time in clip. "
           "Click a cell to pick that switch below (double-click clears).")
i, j = np.nonzero(dens)
df = pd.DataFrame({"from": [labels[a] for a in i], "to": [labels[b] for b in j],
                   "source": [order[a] for a in i], "dest": [order[b] for b in j], "density": dens[i, j]})
pick = alt.selection_point(name="transition", fields=["source", "dest"])
event = st.altair_chart(alt.Chart(df).mark_rect().encode(
    x=alt.X("to:N", sort=labels, axis=alt.Axis(labels=False, ticks=False)),
    y=alt.Y("from:N", sort=labels, axis=alt.Axis(labels=False, ticks=False)),
    color=alt.Color("density:Q", scale=alt.Scale(scheme="magma")),
    opacity=alt.condition(pick, alt.value(1.0), alt.value(0.35)),
    tooltip=["from", "to", "source", "dest", "density"]).add_params(pick),
    width="stretch", on_select="rerun", key=f"density_{run}")
st.subheader("fragment usage per clip")
st.dataframe(pd.DataFrame(usage), hide_index=True)


@st.cache_data(show_spinner="rendering the reference poses …", max_entries=64, persist="disk")
def poses(path: str, key: tuple, source: int, dest: int):
    """The source's end pose and the dest's start pose (reference motion, not simulated)."""
    from analyses.switches import reference_pose_images, switch_env
    ctrl = switch_env(path)
    try:
        return (reference_pose_images(path, source, ("end",), ctrl=ctrl)[0],
                reference_pose_images(path, dest, ("start",), ctrl=ctrl)[0])
    finally:
        ctrl.env.close()


@st.cache_data(show_spinner="re-simulating the switch …", max_entries=16, persist="disk")
def resimulated(path: str, key: tuple, source: int, dest: int, follow: int):
    from analyses.switches import simulate_switch, switch_video
    r = simulate_switch(path, source, dest, follow=follow, frames=True)
    video = switch_video(r)
    return {k: v for k, v in r.items() if k != "frames"}, video


@st.cache_data(show_spinner="re-simulating switches for every skill pair …", max_entries=8, persist="disk")
def survival(path: str, key: tuple, trials: int, follow: int, dest: str):
    from analyses.switches import switch_survival
    return switch_survival(path, trials=trials, follow=follow, dest=dest)


st.subheader("Re-simulate a switch")
frags = load_fragments(lib_path)["fragments"]
st.caption(f"From the source fragment's reference state, on an empty floor: the source fragment, then the dest "
           f"fragment and its clip on (looping a cyclic clip) for the given steps, or until a fall. Library "
           f"`{lib_path}`; default: this run's most frequent transition, or the cell clicked above. Video: blue "
           "bar while the source runs, orange after the switch.")
src_key, dst_key, picked_key = f"switch_source_{run}", f"switch_dest_{run}", f"switch_picked_{run}"
src0, dst0 = top if top is not None else (0, min(1, len(frags) - 1))
st.session_state.setdefault(src_key, src0)
st.session_state.setdefault(dst_key, dst0)
picked = selected_transition(event)
if picked is not None and picked != st.session_state.get(picked_key):  # a newly clicked cell sets both inputs
    st.session_state[src_key], st.session_state[dst_key] = picked
st.session_state[picked_key] = picked  # kept, so that the inputs stay free to change by hand
c = st.columns(3)
source = int(c[0].number_input("source fragment", 0, len(frags) - 1, key=src_key))
dest = int(c[1].number_input("dest fragment", 0, len(frags) - 1, key=dst_key))
follow = int(c[2].number_input("steps after the switch", 1, 300, 30, key="switch_follow"))
for name, i in (("source", source), ("dest", dest)):
    f = frags[i]
    st.markdown(f"**{name}** {i}: skill `{f['skill']}`, clip `{f['clip']}`, fragment {f['index']}, "
                f"phase {f['tau_start']:.3f}–{f['tau_end']:.3f}")
end_pose, start_pose = poses(lib_path, stamp(lib_path), source, dest)
p = st.columns(2)
for col, img, name, i, when, tau in ((p[0], end_pose, "source", source, "end", "tau_end"),
                                      (p[1], start_pose, "dest", dest, "start", "tau_start")):
    f = frags[i]
    col.image(img, caption=f"{name} {i} {when} pose: clip {f['clip']}, fragment {f['index']}, phase {f[tau]:.3f}")
st.caption("The reference poses a cold switch joins (the clips' reference motion at the control rate, placed at "
           "the origin, not simulated).")
wanted = (lib_path, source, dest, follow)
if st.button("re-simulate the switch"):
    st.session_state["switch_shown"] = wanted
if st.session_state.get("switch_shown") == wanted:
    res, video = resimulated(lib_path, stamp(lib_path), source, dest, follow)
    m = st.columns(3)
    m[0].metric("steps survived after the switch", f"{res['steps']}/{follow}")
    m[1].metric("fell", "yes" if res["fell"] else "no")
    m[2].metric("ended by", res["ended"].replace("_", " "))
    st.video(video)

with st.expander("Switch survival by skill pair"):
    st.caption("For every ordered pair of skills (A, B): source fragments spread over A's, dest in B with the start "
               "key nearest the source's end key (standardised over the library) or drawn at random; A → A "
               "continues in the clip (the control). Survival: no fall within the followed steps; completed: ran "
               "them all (a non-cyclic dest clip may end first).")
    c = st.columns(3)
    trials = int(c[0].number_input("source fragments per pair", 1, 64, 8, key="survival_trials"))
    s_follow = int(c[1].number_input("steps followed", 1, 300, 30, key="survival_follow"))
    how = c[2].radio("dest fragment", ("nearest", "random"), horizontal=True, key="survival_dest")
    asked = (lib_path, trials, s_follow, how)
    if st.button("compute switch survival"):
        st.session_state["survival_shown"] = asked
    if st.session_state.get("survival_shown") == asked:
        r = survival(lib_path, stamp(lib_path), trials, s_follow, how)
        cells = pd.DataFrame([{"source skill": a, "dest skill": b, "survival": r["survival"][i][j],
                               "completed": r["completed"][i][j], "mean steps": r["mean_steps"][i][j]}
                              for i, a in enumerate(r["rows"]) for j, b in enumerate(r["cols"])])
        base = alt.Chart(cells).encode(x=alt.X("dest skill:N", sort=r["cols"]),
                                       y=alt.Y("source skill:N", sort=r["rows"]))
        st.altair_chart(base.mark_rect().encode(
            color=alt.Color("survival:Q", scale=alt.Scale(scheme="magma", domain=[0, 1])),
            tooltip=["source skill", "dest skill", "survival", "completed", "mean steps"])
            + base.mark_text(color="white").encode(text=alt.Text("survival:Q", format=".2f")), width="stretch")
        st.dataframe(pd.DataFrame(r["trials"]), hide_index=True)
        st.caption(f"commit {r['provenance']['commit'][:12]}, fragments sha256 "
                   f"{r['provenance']['fragments_sha256'][:12]}…, seed {r['provenance']['seed']}")
