"""AMASS `*_poses.npz` motions and optional user-supplied SMPL model files, loaded as the release does.

- poses: SMPL-H axis-angle (T, 156) or SMPL (T, 72); 24 joints are kept, joint 23 (right hand)
  taken from SMPL-H joint 37 (pose values 111:114), as the release does.
- resampling to 30 fps: every step-th frame when the rate is a multiple of 30 (the release's
  `[::round(rate / 30)]`), else interpolation (quaternion slerp, linear translation).
- frame: `amass` applies the release's rotation [[1,0,0],[0,0,1],[0,-1,0]] (z-up AMASS -> y-up) to the
  translation and the root rotation; `yup` takes the data as already y up, +x left, facing +z.
- SMPL model (.npz or .pkl): v_template, J_regressor, weights, kintree_table, shapedirs. Pickles
  are read with a restricted unpickler that can only rebuild numpy arrays, scipy sparse matrices
  and chumpy arrays (as plain arrays); anything else is refused without being run.
"""

from __future__ import annotations

import io
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse

from reference_runtime.constants import FPS, N_JOINTS, SMPL_PARENTS
from reference_runtime.errors import InputError
from reference_runtime.frontend.faults import slerp
from reference_runtime.io.files import existing_file, load_npz, require_array
from reference_runtime.body.rotations import (
    axis_angle_to_matrix, axis_angle_to_quaternion, local_to_global, quaternion_to_matrix,
)
from reference_runtime.body.skeleton import Skeleton

from mobileposer_export.synth.imu import SENSOR_VERTICES

AMASS_TO_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
FRAMES = ("yup", "amass")
SMPLH_RIGHT_HAND = 37  # SMPL-H joint whose rotation becomes joint 23
SMPL_MODEL_KEYS = ("v_template", "J_regressor", "weights", "kintree_table", "shapedirs")


@dataclass
class MotionData:
    pose: np.ndarray        # (T, 24, 3, 3) local rotations, root global, in the y-up frame
    tran: np.ndarray        # (T, 3)
    betas: np.ndarray | None
    fps: float
    source_fps: float


def pose_values_to_24(poses: np.ndarray, source) -> np.ndarray:
    """(T, 156) SMPL-H or (T, 72) SMPL axis-angle -> (T, 24, 3), joint 23 from SMPL-H joint 37."""
    t, width = poses.shape
    if width == 156:
        full = poses.reshape(t, 52, 3)
        out = full[:, :N_JOINTS].copy()
        out[:, 23] = full[:, SMPLH_RIGHT_HAND]
        return out
    if width == 72:
        return poses.reshape(t, N_JOINTS, 3).copy()
    raise InputError(source, "poses", f"expected 156 (SMPL-H) or 72 (SMPL) values per frame, got {width}")


def resample(axis_angle: np.ndarray, tran: np.ndarray, source_fps: float, target_fps: float = FPS):
    """Axis-angle (T, J, 3) and translation (T, 3) at source_fps -> rotation matrices and tran at target_fps."""
    ratio = source_fps / target_fps
    step = round(ratio)
    if step >= 1 and abs(ratio - step) <= 0.02 * step:
        return axis_angle_to_matrix(axis_angle[::step]), tran[::step].copy()
    t = axis_angle.shape[0]
    duration = (t - 1) / source_fps
    times = np.arange(int(np.floor(duration * target_fps)) + 1) / target_fps
    pos = times * source_fps
    i0 = np.minimum(np.floor(pos).astype(int), t - 1)
    i1 = np.minimum(i0 + 1, t - 1)
    w = (pos - i0)[:, None]
    quats = axis_angle_to_quaternion(axis_angle)
    q = slerp(quats[i0], quats[i1], w)  # (T, 1) broadcast over joints and quaternion components
    return quaternion_to_matrix(q), tran[i0] * (1 - w) + tran[i1] * w


def to_frame(pose: np.ndarray, tran: np.ndarray, frame: str):
    """Apply the release's AMASS rotation to the translation and the root rotation (`amass`), or nothing."""
    if frame not in FRAMES:
        raise ValueError(f"unknown frame {frame!r}; expected one of {', '.join(FRAMES)}")
    if frame == "yup":
        return pose, tran
    pose = pose.copy()
    pose[:, 0] = AMASS_TO_YUP @ pose[:, 0]
    return pose, tran @ AMASS_TO_YUP.T


def load_motion(path, frame: str = "amass", target_fps: float = FPS) -> MotionData:
    """A MOTION.npz / AMASS *_poses.npz: `poses`, `trans`, `mocap_framerate` (optional `betas`)."""
    data = load_npz(path)
    poses = require_array(data, "poses", path, ndim=2)
    trans = require_array(data, "trans", path, shape_tail=(3,), ndim=2)
    if poses.shape[0] != trans.shape[0]:
        raise InputError(path, "trans", f"has {trans.shape[0]} frames but poses has {poses.shape[0]}")
    if poses.shape[0] < 2:
        raise InputError(path, "poses", f"expected at least 2 frames, got {poses.shape[0]}")
    rate = require_array(data, "mocap_framerate", path)
    if rate.size != 1 or not float(rate.reshape(-1)[0]) > 0:
        raise InputError(path, "mocap_framerate", f"expected one positive number, got {rate.tolist()}")
    source_fps = float(rate.reshape(-1)[0])
    aa = pose_values_to_24(poses.astype(np.float64), path)
    pose, tran = resample(aa, trans.astype(np.float64), source_fps, target_fps)
    pose, tran = to_frame(pose, tran, frame)
    betas = data.get("betas")
    betas = None if betas is None else np.asarray(betas, dtype=np.float64).reshape(-1)
    return MotionData(pose, tran, betas, target_fps, source_fps)


# ---- SMPL model files --------------------------------------------------------------------------


class _StateHolder:
    """Stand-in for a pickled class: keeps the state it is given and runs nothing."""

    def __setstate__(self, state):
        self.state = state


class _SparseStandIn(_StateHolder):
    kind = "csc"


class _CsrStandIn(_StateHolder):
    kind = "csr"


class _ChumpyStandIn(_StateHolder):
    pass


def _safe_reconstructor(cls, base, state):
    """copyreg._reconstructor limited to our stand-ins on a plain object base."""
    if not (isinstance(cls, type) and issubclass(cls, _StateHolder)) or base is not object or state is not None:
        raise pickle.UnpicklingError(f"refused reconstruction of {cls!r} on {base!r}")
    return object.__new__(cls)


class SafeUnpickler(pickle.Unpickler):
    """Rebuilds only numpy arrays, scipy sparse matrices and chumpy arrays (as stand-ins)."""

    def find_class(self, module, name):
        if (module, name) in (("numpy", "ndarray"), ("numpy", "dtype")):
            return getattr(np, name)
        if module in ("numpy.core.multiarray", "numpy._core.multiarray") and name in ("_reconstruct", "scalar"):
            import numpy._core.multiarray as multiarray
            return getattr(multiarray, name)
        if (module, name) in (("copy_reg", "_reconstructor"), ("copyreg", "_reconstructor")):
            return _safe_reconstructor
        if (module, name) in (("__builtin__", "object"), ("builtins", "object")):
            return object
        if (module, name) == ("_codecs", "encode"):
            import codecs
            return codecs.encode
        if module.startswith("scipy.sparse") and name in ("csc_matrix", "csr_matrix"):
            return _SparseStandIn if name == "csc_matrix" else _CsrStandIn
        if module.split(".")[0] == "chumpy":
            return _ChumpyStandIn
        raise pickle.UnpicklingError(f"refused to load {module}.{name}: an SMPL model file holds only arrays")


def _plain(value, source, key):
    """Stand-ins -> numpy / scipy objects."""
    if isinstance(value, (_SparseStandIn, _CsrStandIn)):
        st = value.state if isinstance(value.state, dict) else {}
        try:
            parts = (np.asarray(st["data"]), np.asarray(st["indices"]), np.asarray(st["indptr"]))
            shape = tuple(st.get("_shape") or st.get("shape"))
        except (KeyError, TypeError):
            raise InputError(source, key, "sparse matrix without data/indices/indptr/shape") from None
        make = scipy.sparse.csc_matrix if value.kind == "csc" else scipy.sparse.csr_matrix
        return make(parts, shape=shape)
    if isinstance(value, _ChumpyStandIn):
        st = value.state if isinstance(value.state, dict) else {}
        if isinstance(st.get("x"), np.ndarray):
            return st["x"]
        raise InputError(source, key, "a chumpy object without a plain array value; re-save the model with "
                                      "numpy arrays (e.g. np.savez with v_template, J_regressor, weights, "
                                      "kintree_table, shapedirs)")
    return value


def read_model_file(path) -> dict:
    path = existing_file(path, "SMPL model file")
    if path.suffix == ".npz":
        return load_npz(path)
    if path.suffix != ".pkl":
        raise InputError(path, None, "expected an SMPL model as .npz or .pkl")
    raw = path.read_bytes()
    try:
        obj = SafeUnpickler(io.BytesIO(raw), encoding="latin1").load()
    except pickle.UnpicklingError as exc:
        raise InputError(path, None, f"refused: {exc}") from None
    except (EOFError, ValueError, TypeError, AttributeError) as exc:
        raise InputError(path, None, f"not a readable SMPL pickle ({exc})") from None
    if not isinstance(obj, dict):
        raise InputError(path, None, f"expected a dict of arrays, got {type(obj).__name__}")
    return {k: _plain(v, path, k) for k, v in obj.items() if k in SMPL_MODEL_KEYS}


@dataclass
class BodyModel:
    """The parts of SMPL the release uses: shaped rest joints and skinning of the sensor vertices."""
    v_template: np.ndarray   # (V, 3)
    j_regressor: scipy.sparse.csr_matrix | np.ndarray  # (24, V)
    weights: np.ndarray      # (V, 24)
    parents: tuple[int, ...]
    shapedirs: np.ndarray    # (V, 3, B)
    name: str = "smpl"

    def shaped(self, betas=None):
        """Rest vertices (V, 3) and joints (24, 3) for a body shape."""
        v = self.v_template
        if betas is not None and len(betas):
            b = np.zeros(self.shapedirs.shape[-1])
            n = min(len(b), len(betas))
            b[:n] = np.asarray(betas, dtype=np.float64)[:n]
            v = v + self.shapedirs @ b
        return v, np.asarray(self.j_regressor @ v)

    def skeleton(self, betas=None) -> Skeleton:
        _, joints = self.shaped(betas)
        return Skeleton(SMPL_PARENTS, (joints - joints[0]).astype(np.float32), f"{self.name}-shaped")

    def forward(self, pose: np.ndarray, tran: np.ndarray, betas=None, vertex_ids=SENSOR_VERTICES):
        """Global joints (T, 24, 3) and the listed skinned vertices (T, K, 3) for local rotations (T, 24, 3, 3)."""
        v_rest, j_rest = self.shaped(betas)
        glob = local_to_global(pose, self.parents)
        joints = np.empty(pose.shape[:1] + (N_JOINTS, 3))
        joints[:, 0] = j_rest[0]
        for i, p in enumerate(self.parents):
            if p >= 0:
                joints[:, i] = joints[:, p] + glob[:, p] @ (j_rest[i] - j_rest[p])
        # linear blend skinning: v = sum_j w_j (R_j (v_rest - J_j) + p_j)
        ids = list(vertex_ids)
        local = v_rest[ids][None, :, None, :] - j_rest[None, None]            # (1, K, 24, 3)
        moved = np.einsum("tjab,tkjb->tkja", glob, np.broadcast_to(local, (pose.shape[0],) + local.shape[1:]))
        verts = np.einsum("kj,tkja->tka", self.weights[ids], moved + joints[:, None])
        return joints + tran[:, None], verts + tran[:, None]


def load_body_model(path) -> BodyModel:
    data = read_model_file(path)
    missing = [k for k in SMPL_MODEL_KEYS if k not in data]
    if missing:
        raise InputError(path, missing[0], f"missing; an SMPL model needs {', '.join(SMPL_MODEL_KEYS)}")
    v = np.asarray(data["v_template"], dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] <= max(SENSOR_VERTICES):
        raise InputError(path, "v_template", f"expected (V, 3) with V > {max(SENSOR_VERTICES)}, got {v.shape}")
    jr = data["J_regressor"]
    jr = jr.tocsr().astype(np.float64) if scipy.sparse.issparse(jr) else np.asarray(jr, dtype=np.float64)
    if jr.shape != (N_JOINTS, v.shape[0]):
        raise InputError(path, "J_regressor", f"expected ({N_JOINTS}, {v.shape[0]}), got {jr.shape}")
    w = np.asarray(data["weights"], dtype=np.float64)
    if w.shape != (v.shape[0], N_JOINTS):
        raise InputError(path, "weights", f"expected ({v.shape[0]}, {N_JOINTS}), got {w.shape}")
    kin = np.asarray(data["kintree_table"]).astype(np.int64)
    if kin.shape != (2, N_JOINTS):
        raise InputError(path, "kintree_table", f"expected (2, {N_JOINTS}), got {kin.shape}")
    parents = [-1] + [int(x) for x in kin[0, 1:]]
    if tuple(parents) != SMPL_PARENTS:
        raise InputError(path, "kintree_table", f"expected the SMPL tree {list(SMPL_PARENTS)}, got {parents}")
    sd = np.asarray(data["shapedirs"], dtype=np.float64)
    if sd.ndim != 3 or sd.shape[:2] != v.shape:
        raise InputError(path, "shapedirs", f"expected ({v.shape[0]}, 3, B), got {sd.shape}")
    return BodyModel(v, jr, w, SMPL_PARENTS, sd, Path(path).stem)
