"""Saliency: where in the egocentric frame the high level's choice is sensitive (paper §3.2,
Fig. 7), every map of the analysed episodes on one scale; computed on request. Below, on
request too, the counterfactual check: the episodes re-run closed loop with the salient
region of every frame occluded, against a control occlusion (analyses/occlusion.py)."""
import pandas as pd
import streamlit as st

from analyses.catalog import recorded_runs, stamp
from analyses.episodes import episode_index

st.title("Saliency")
runs = {k: v for k, v in recorded_runs(st.session_state["runs_dir"]).items()}
vision = {}
for name, folder in runs.items():
    rows = episode_index(folder)
    if rows and rows[0]["task"] != "go_to_target":
        vision[name] = (folder, rows)
if not vision:
    st.info("Saliency needs recorded episodes of a vision task (walls, gaps, forage): "
            "`hvc eval-hl <run> --record`.")
    st.stop()
run = st.selectbox("run", list(vision))
folder, rows = vision[run]
method = st.selectbox("method", ["gradient", "perturbation", "integrated_gradients", "smoothgrad"])
target = st.selectbox("for", ["actor", "critic"]) if method == "perturbation" else "actor"
files = [r["path"] for r in rows][:4]


@st.cache_data(show_spinner="computing saliency …", max_entries=8, persist="disk")
def compute(paths: tuple, method: str, target: str, key: tuple):
    import torch
    from analyses import saliency as S
    from analyses.records_io import agent_of, load_records
    torch.set_num_threads(1)
    recs = load_records(list(paths))
    res = S.saliency_set(agent_of(recs[0]), recs, method=method, target=target)
    tiles = []
    for rec, r in zip(recs, res):
        for t, m in list(zip(r["steps"], r["maps"]))[:8]:
            tiles.append((f"episode {rec['attrs']['seed']}, step {int(t)}", S.overlay(rec["steps"]["frame"][t], m)))
    return tiles, float(res[0]["clip"])


if st.button("compute saliency maps", type="primary") or st.session_state.get(f"sal-{run}-{method}-{target}"):
    st.session_state[f"sal-{run}-{method}-{target}"] = True
    tiles, clip = compute(tuple(files), method, target, stamp(*files))
    st.caption(f"{len(tiles)} decisions; one clip value g = {clip:.3g} and normaliser for all maps")
    cols = st.columns(4)
    for i, (cap, img) in enumerate(tiles):
        cols[i % 4].image(img, caption=cap, width=192)
else:
    st.dataframe(pd.DataFrame(rows).drop(columns=["path"]), hide_index=True)


@st.cache_data(show_spinner="re-running the episodes with and without occlusion …", max_entries=8, persist="disk")
def occlusion(paths: tuple, fraction: float, key: tuple):
    import torch
    from analyses.occlusion import occlusion_check
    from analyses.records_io import load_records
    torch.set_num_threads(1)
    return occlusion_check(None, load_records(list(paths)), fraction=fraction, seed=0)


with st.expander("Counterfactual: occlude the salient region"):
    st.caption("Each episode re-run from its recorded start (same seed, layout and start state) with the agent "
               "acting greedily, three times: unoccluded; with the top share of each decision frame's gradient "
               "saliency (computed on the fly, for the action it would take) blurred in that frame and every "
               "frame up to the next decision; and with the same pixels shifted elsewhere (the control). The "
               "claim holds when the salient occlusion changes decisions and return more than the control.")
    fraction = float(st.number_input("share of the frame occluded", 0.01, 1.0, 0.1, 0.01, key="occlusion_fraction"))
    asked = (tuple(files), fraction)
    if st.button("run the occlusion check"):
        st.session_state["occlusion_shown"] = asked
    if st.session_state.get("occlusion_shown") == asked:
        r = occlusion(tuple(files), fraction, stamp(*files))
        st.dataframe(pd.DataFrame(r["conditions"]), hide_index=True)
        st.markdown(f"**{r['verdict']}** — decisions changed: {r['direction']['decisions_changed']}; "
                    f"|Δ return|: {r['direction']['mean_abs_return_change']}; log π drop: "
                    f"{r['direction']['mean_logp_drop']}")
        st.dataframe(pd.DataFrame([{"episode": row["seed"], "recorded return": row["recorded_return"],
                                    **{f"{c} return": row[c]["return"] for c in ("none", "salient", "control")},
                                    **{f"{c} changed": f"{row[c]['changed']}/{row[c]['compared']}"
                                       for c in ("salient", "control")}} for row in r["records"]]),
                     hide_index=True)
        p = r["provenance"]
        st.caption(f"{p['episodes']} episodes, {p['pixels_per_decision']} pixels a decision; commit "
                   f"{p['commit'][:12]}, checkpoint sha256 {p['checkpoint_sha256'][:12]}…, seed {p['seed']}")
