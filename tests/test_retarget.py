import numpy as np
import pytest

from hvc_core.mocap.bvh import parse_bvh
from hvc_core.mocap.importer import drop_tpose
from tests.conftest import mocap_files


@pytest.fixture(scope="module")
def retargeted(mocap_dir, importer):
    out = {}
    for p in mocap_files():
        bvh, _ = drop_tpose(parse_bvh(p))
        out[p.stem] = importer.retargeter.retarget(bvh)
    return out


def test_fk_of_retargeted_poses_reproduces_bvh_joints_within_reported_error(retargeted, importer):
    r = importer.retargeter
    for cid, res in retargeted.items():
        pos = r.body_positions(res.qpos, res.bodies)
        err = np.linalg.norm(pos - res.targets, axis=-1)
        assert err.mean() == pytest.approx(res.fit_error_mean, abs=1e-12)
        assert err.max() <= res.fit_error_max + 1e-12
        # The targets are the BVH joints: a root-relative check against raw BVH FK shape
        # (up to the per-segment retargeting) — the hips target follows the BVH root path.
        assert err.max() < 0.1, cid


def test_mean_fit_error_over_shared_clips(retargeted):
    means = {cid: res.fit_error_mean for cid, res in retargeted.items()}
    print("fit error (m):", {k: round(v, 4) for k, v in means.items()})
    assert np.mean(list(means.values())) <= 0.05
    assert max(means.values()) <= 0.05


def test_joint_limits_respected_and_quaternions_unit(retargeted, importer):
    h = importer.retargeter.humanoid
    lo, hi = h.joint_range.T
    for res in retargeted.values():
        q = res.qpos[:, h.joint_qpos]
        assert (q >= lo - 1e-9).all() and (q <= hi + 1e-9).all()
        assert np.allclose(np.linalg.norm(res.qpos[:, 3:7], axis=1), 1.0)


def test_root_follows_bvh_hips_path(mocap_dir, retargeted, importer):
    """The root trajectory is the BVH hips trajectory, axes changed and scaled."""
    bvh, _ = drop_tpose(parse_bvh(mocap_dir / "09_04.bvh"))
    res = retargeted["09_04"]
    hips = bvh.motion[:, :3]
    src_t = np.arange(len(hips)) * bvh.frame_time
    # BVH Z (forward) -> world X; BVH X -> world Y.
    dz = np.interp(res.times, src_t, hips[:, 2]) - hips[0, 2]
    travelled_world = res.qpos[:, 0] - res.qpos[0, 0]
    ratio = travelled_world[-1] / (dz[-1] * res.global_scale)
    assert ratio == pytest.approx(1.0, abs=0.05)


def test_resampled_to_30_hz(retargeted, mocap_dir):
    bvh = parse_bvh(mocap_dir / "12_01.bvh")
    res = retargeted["12_01"]
    assert np.allclose(np.diff(res.times), 1 / 30)
    assert res.times[-1] <= (bvh.num_frames - 2) * bvh.frame_time + 1e-9


def test_unmappable_hierarchy(tmp_path, importer):
    from hvc_core.mocap.mapping import MappingError
    from tests.synthetic import TWO_JOINT
    p = tmp_path / "robot.bvh"
    p.write_text(TWO_JOINT)
    with pytest.raises(MappingError, match="hierarchy cannot be mapped"):
        importer.retargeter.retarget(parse_bvh(p))


def test_custom_mapping_file(tmp_path):
    from hvc_core.mocap.mapping import CMU_MAPPING, MappingError, load_mapping
    f = tmp_path / "map.txt"
    f.write_text("# cmu\n" + "\n".join(f"{k} {v}" for k, v in CMU_MAPPING.items()) + "\n")
    assert load_mapping(f) == CMU_MAPPING
    f.write_text("Hips root\nLeftLeg\n")
    with pytest.raises(MappingError, match=r"map.txt:2: expected 'bvh_joint humanoid_body'"):
        load_mapping(f)
