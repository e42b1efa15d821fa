"""Tasks: the paper's five tasks, the random floors of every task × controller, and a
random high level playing one of them (rendered on request)."""
import altair as alt
import streamlit as st

from analyses.tasks import floors_table, random_agent_video, task_table

st.title("Tasks")
st.dataframe(task_table(), hide_index=True)
floors = floors_table()
st.subheader("random floors (hvc tasks floors: a uniform-random high level, 50 episodes)")
if floors.empty:
    st.info("No floors table yet: `hvc tasks floors --out hvc_core/data/floors.json`.")
else:
    task = st.selectbox("task", sorted(floors["task"].unique()))
    sub = floors[floors["task"] == task]
    bars = alt.Chart(sub).mark_bar().encode(x=alt.X("controller:N"), y=alt.Y("mean_return:Q", title="mean return"))
    ci = alt.Chart(sub).mark_rule().encode(x="controller:N", y="ci95_low:Q", y2="ci95_high:Q")
    st.altair_chart(bars + ci, width="stretch")
    st.dataframe(sub, hide_index=True)

st.subheader("watch a random high level")
c1, c2, c3 = st.columns(3)
t = c1.selectbox("task ", ["go_to_target", "walls", "gaps", "forage", "heterogeneous_forage"])
c = c2.selectbox("controller", ["fragments", "switching", "steerable", "end_to_end", "ball"])
seed = c3.number_input("seed", min_value=0, value=0, step=1)


@st.cache_data(show_spinner="rendering episodes …", max_entries=8, persist="disk")
def video(task: str, controller: str, s: int):
    return random_agent_video(task, controller, seed=s)


if st.button("render"):
    data, summary = video(t, c, int(seed))
    st.video(data)
    st.json(summary, expanded=False)
