"""AMASS-layout motion files and SMPL-like model files written by this test, loaded as released."""

from __future__ import annotations

import copyreg
import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse
from scipy.spatial.transform import Rotation

from mobileposer_export.motion.amass import AMASS_TO_YUP, SafeUnpickler, load_body_model, load_motion, read_model_file
from mobileposer_export.synth.imu import SENSOR_VERTICES
from reference_runtime.constants import SMPL_PARENTS
from reference_runtime.errors import InputError

N_VERTS = 6890


def _amass_file(path, frames=48, fps=120.0, width=156, seed=0):
    rng = np.random.default_rng(seed)
    poses = rng.normal(0, 0.3, (frames, width)).astype(np.float64)
    trans = np.cumsum(rng.normal(0, 0.01, (frames, 3)), axis=0)
    np.savez(path, poses=poses, trans=trans, mocap_framerate=np.array(fps), betas=rng.normal(0, 1, 16),
             gender=np.array("neutral"))
    return poses, trans


def test_amass_npz_keeps_24_joints_with_joint_23_from_smplh_37_downsampled_and_rotated(tmp_path):
    path = tmp_path / "seq_poses.npz"
    poses, trans = _amass_file(path, frames=48, fps=120.0)
    data = load_motion(path, frame="amass")
    assert data.pose.shape == (12, 24, 3, 3) and data.source_fps == 120.0
    src = poses[::4].reshape(12, 52, 3)
    want = Rotation.from_rotvec(src[:, :24].reshape(-1, 3)).as_matrix().reshape(12, 24, 3, 3)
    want[:, 23] = Rotation.from_rotvec(src[:, 37]).as_matrix()
    want[:, 0] = AMASS_TO_YUP @ want[:, 0]
    np.testing.assert_allclose(data.pose, want, atol=1e-9)
    np.testing.assert_allclose(data.tran, trans[::4] @ AMASS_TO_YUP.T, atol=1e-12)
    # z up in AMASS becomes y up: a purely vertical AMASS translation is vertical here
    np.testing.assert_allclose(AMASS_TO_YUP @ np.array([0, 0, 1.0]), [0, 1, 0])


def test_yup_frame_leaves_smpl_72_values_as_they_are(tmp_path):
    path = tmp_path / "m.npz"
    poses, trans = _amass_file(path, frames=10, fps=30.0, width=72)
    data = load_motion(path, frame="yup")
    np.testing.assert_allclose(data.pose, Rotation.from_rotvec(poses.reshape(-1, 3)).as_matrix().reshape(10, 24, 3, 3),
                               atol=1e-9)
    np.testing.assert_allclose(data.tran, trans)


def test_non_multiple_rates_are_interpolated(tmp_path):
    path = tmp_path / "m.npz"
    frames = 51
    t = np.arange(frames) / 50.0
    poses = np.zeros((frames, 72))
    poses[:, 1] = 0.8 * t  # root turns steadily about y
    trans = np.stack([t, np.zeros(frames), 2 * t], 1)
    np.savez(path, poses=poses, trans=trans, mocap_framerate=np.array(50.0))
    data = load_motion(path, frame="yup")
    assert data.pose.shape[0] == 31  # 1 s at 30 fps, both ends included
    out_t = np.arange(31) / 30.0
    np.testing.assert_allclose(data.tran[:, 0], out_t, atol=1e-9)
    angles = Rotation.from_matrix(data.pose[:, 0]).as_rotvec()[:, 1]
    np.testing.assert_allclose(angles, 0.8 * out_t, atol=1e-9)


@pytest.mark.parametrize("problem,kwargs", [
    ("156", dict(poses=np.zeros((5, 100)), trans=np.zeros((5, 3)), mocap_framerate=np.array(60.0))),
    ("frames", dict(poses=np.zeros((5, 72)), trans=np.zeros((4, 3)), mocap_framerate=np.array(60.0))),
    ("mocap_framerate", dict(poses=np.zeros((5, 72)), trans=np.zeros((5, 3)))),
    ("positive", dict(poses=np.zeros((5, 72)), trans=np.zeros((5, 3)), mocap_framerate=np.array(0.0))),
])
def test_bad_motion_files_raise_input_errors(tmp_path, problem, kwargs):
    path = tmp_path / "bad.npz"
    np.savez(path, **kwargs)
    with pytest.raises(InputError) as exc:
        load_motion(path)
    assert problem in str(exc.value)


def _smpl_like(seed=0):
    """A tiny random SMPL-like body: the real layout and the SMPL tree, random geometry."""
    rng = np.random.default_rng(seed)
    joints = np.cumsum(rng.normal(0, 0.1, (24, 3)), axis=0)
    owner = rng.integers(0, 24, N_VERTS)
    v_template = joints[owner] + rng.normal(0, 0.05, (N_VERTS, 3))
    weights = rng.random((N_VERTS, 24)) ** 8
    weights[np.arange(N_VERTS), owner] += 1.0
    weights /= weights.sum(axis=1, keepdims=True)
    regressor = np.zeros((24, N_VERTS))
    for j in range(24):
        members = np.flatnonzero(owner == j)[:20]
        regressor[j, members] = 1.0 / len(members)
    kintree = np.stack([np.array([4294967295] + list(SMPL_PARENTS[1:]), dtype=np.int64), np.arange(24)])
    return {"v_template": v_template, "J_regressor": regressor, "weights": weights, "kintree_table": kintree,
            "shapedirs": rng.normal(0, 0.01, (N_VERTS, 3, 10)), "f": rng.integers(0, N_VERTS, (20, 3))}


def test_smpl_npz_gives_shaped_joints_and_skinned_sensor_vertices(tmp_path):
    model = _smpl_like()
    path = tmp_path / "smpl.npz"
    np.savez(path, **model)
    body = load_body_model(path)
    betas = np.linspace(-1, 1, 10)
    v = model["v_template"] + model["shapedirs"] @ betas
    np.testing.assert_allclose(body.skeleton(betas).rest_joints, (model["J_regressor"] @ v) - (model["J_regressor"] @ v)[0],
                               atol=1e-6)
    # a rigid rotation of the root moves every vertex rigidly about the root joint
    frames = 3
    rot = Rotation.from_rotvec([[0.0, 0.3, 0.0], [0.5, 0.0, 0.2], [0.0, 0.0, 0.0]]).as_matrix()
    pose = np.tile(np.eye(3), (frames, 24, 1, 1))
    pose[:, 0] = rot
    tran = np.array([[0.0, 0, 0], [1.0, 2.0, 3.0], [0.0, 0.5, 0]])
    joints, verts = body.forward(pose, tran, betas)
    j_rest = model["J_regressor"] @ v
    want = np.einsum("tij,kj->tki", rot, v[list(SENSOR_VERTICES)] - j_rest[0]) + j_rest[0] + tran[:, None]
    np.testing.assert_allclose(verts, want, atol=1e-9)
    np.testing.assert_allclose(joints, np.einsum("tij,kj->tki", rot, j_rest - j_rest[0]) + j_rest[0] + tran[:, None],
                               atol=1e-9)


def test_smpl_pickle_with_sparse_regressor_and_chumpy_arrays_loads_safely(tmp_path):
    model = _smpl_like(1)
    chumpy = types.ModuleType("chumpy")
    chumpy_ch = types.ModuleType("chumpy.ch")

    class Ch:  # what chumpy's pickles look like: a class from chumpy.ch holding its array as state 'x'
        def __init__(self, x):
            self.x = x

        def __reduce__(self):
            return copyreg._reconstructor, (Ch, object, None), {"x": self.x}

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    chumpy_ch.Ch = Ch
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = chumpy, chumpy_ch
    try:
        payload = dict(model, J_regressor=scipy.sparse.csc_matrix(model["J_regressor"]), shapedirs=Ch(model["shapedirs"]))
        blob = pickle.dumps(payload, protocol=2)
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]
    path = tmp_path / "basicmodel.pkl"
    path.write_bytes(blob)
    data = read_model_file(path)
    np.testing.assert_allclose(data["shapedirs"], model["shapedirs"])
    np.testing.assert_allclose(data["J_regressor"].toarray(), model["J_regressor"])
    body = load_body_model(path)
    np.testing.assert_allclose(body.skeleton().rest_joints,
                               model["J_regressor"] @ model["v_template"] - (model["J_regressor"] @ model["v_template"])[0],
                               atol=1e-6)


class _Evil:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        import os
        return os.system, (f"touch {self.path}",)


def test_pickle_that_would_run_code_is_refused_without_running(tmp_path):
    marker = tmp_path / "ran"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"v_template": _Evil(marker)}, protocol=2))
    with pytest.raises(InputError) as exc:
        load_body_model(path)
    assert "refused" in str(exc.value) and not marker.exists()
    with pytest.raises(pickle.UnpicklingError):
        SafeUnpickler(open(path, "rb")).load()


def test_cli_synth_imu_from_amass_with_smpl_model(tmp_path):
    from mobileposer_export.cli import main
    motion, smpl, out = tmp_path / "walk_poses.npz", tmp_path / "smpl.npz", tmp_path / "o.npz"
    _amass_file(motion, frames=120, fps=60.0)
    np.savez(smpl, **_smpl_like(2))
    with pytest.raises(SystemExit) as exit_info:
        main(["synth-imu", str(motion), "--frame", "amass", "--smpl", str(smpl), "--out", str(out)])
    assert exit_info.value.code == 0
    with np.load(out) as data:
        assert data["imu"].shape == (60, 60) and data["joints"].shape == (60, 24, 3)
        assert np.isfinite(data["imu"]).all()
