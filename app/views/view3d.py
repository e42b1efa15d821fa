"""3-D: the scene as the agent saw it — points lifted from the recorded egocentric depth with
the recorded camera intrinsics and pose, coloured by RGB — and the walker's path; rendered
offscreen by open3d on request, with the .ply to download."""
import streamlit as st

from analyses.catalog import recorded_runs, stamp
from analyses.episodes import episode_index

st.title("3-D")
vision = {n: (f, rows) for n, f in recorded_runs(st.session_state["runs_dir"]).items()
          if (rows := episode_index(f)) and rows[0]["task"] != "go_to_target"}
if not vision:
    st.info("3-D views need recorded episodes of a vision task (they hold depth): `hvc eval-hl <run> --record`.")
    st.stop()
run = st.selectbox("run", list(vision))
folder, rows = vision[run]
ep = st.selectbox("episode", [r["file"] for r in rows])
path = next(r["path"] for r in rows if r["file"] == ep)


@st.cache_data(show_spinner="lifting depth to points and rendering …", max_entries=8, persist="disk")
def render(p: str, key: tuple):
    import tempfile
    from pathlib import Path
    from analyses.view3d import episode_cloud, render_png, trajectory, write_ply
    from hvc_core.runs.records import read_record
    rec = read_record(p)
    P, C = episode_cloud(rec, every=max(1, len(rec["steps"]["reward"]) // 10))
    with tempfile.TemporaryDirectory() as d:
        png = render_png(P, C, Path(d) / "v.png", path_points=trajectory(rec))
        ply = write_ply(P, C, Path(d) / "scene.ply")
        return png.read_bytes(), ply.read_bytes(), len(P)


if st.button("render in 3-D", type="primary") or st.session_state.get(f"3d-{path}"):
    st.session_state[f"3d-{path}"] = True
    png, ply, n = render(path, stamp(path))
    st.image(png, caption=f"{n} points from the recorded depth; red: the root's path")
    st.download_button("download the point cloud (.ply)", ply, file_name="scene.ply")
