"""Skills: per clip, the reference kinematic playback beside the physics rollout of its
policy, per-term tracking error over time, and the retarget fit error."""
import altair as alt
import pandas as pd
import streamlit as st

from analyses.catalog import stamp as stamp_of
from analyses.skills import DEFAULT_SKILL, available_skills, skill_view

st.title("Skills")
skills = available_skills(st.session_state["runs_dir"])
if not skills:
    st.info("No skills yet: train one with `hvc train-ll`, or use a checkout with the shipped zoo.")
    st.stop()
names = list(skills)
name = st.selectbox("skill", names, index=names.index(DEFAULT_SKILL) if DEFAULT_SKILL in names else 0)
start = st.number_input("start frame", min_value=0, value=0, step=1)


@st.cache_data(show_spinner="rolling out the policy …", max_entries=8)
def cached_view(path: str, start_frame: int, stamp: tuple):
    return skill_view(path, start_frame)


r = cached_view(str(skills[name]), int(start), stamp_of(skills[name]))
c = r["clip"]
cols = st.columns(4)
cols[0].metric("clip", c["id"])
cols[1].metric("steps tracked", f"{r['steps']} / {r['budget']}")
cols[2].metric("mean reward", f"{sum(r['rewards']) / max(len(r['rewards']), 1):.3f}")
cols[3].metric("retarget fit error (mean / max)", f"{c['fit_error_mean_m'] * 100:.2f} / {c['fit_error_max_m'] * 100:.2f} cm")
left, right = st.columns(2)
left.caption("reference (kinematic playback)")
left.video(r["reference"])
right.caption("physics rollout of the policy" + (" — fell" if r["fell"] else ""))
right.video(r["physics"])

terms = pd.DataFrame(r["energies"])
terms["step"] = range(1, len(terms) + 1)
long = terms.melt(id_vars="step", value_vars=[k for k in terms.columns if k not in ("step", "total")],
                  var_name="term", value_name="energy")
st.subheader("tracking error per term")
st.altair_chart(alt.Chart(long).mark_line().encode(x="step:Q", y="energy:Q", color="term:N"), width="stretch")
st.subheader("reward per step")
st.altair_chart(alt.Chart(pd.DataFrame({"step": terms["step"], "reward": r["rewards"]})).mark_line().encode(
    x="step:Q", y=alt.Y("reward:Q", scale=alt.Scale(domain=[0, 1]))), width="stretch")
