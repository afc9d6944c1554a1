"""Rest skeleton: SMPL kinematic tree plus 24 rest joint positions (metres, y up, +x left, facing +z)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reference_runtime.constants import JOINT_NAMES, LEFT_FOOT, N_JOINTS, RIGHT_FOOT, SMPL_PARENTS
from reference_runtime.errors import InputError
from reference_runtime.io.files import read_json

# Our own adult rest pose (about 1.75 m tall, T-pose), built from segment lengths typical of
# anthropometric tables (thigh ~0.245 H, shank ~0.246 H, upper arm ~0.186 H, forearm ~0.146 H).
_DEFAULT_REST = (
    (0.000, 0.000, 0.000),    # pelvis
    (0.062, -0.088, -0.012),  # l_hip
    (-0.062, -0.088, -0.012),  # r_hip
    (0.000, 0.112, -0.024),   # spine1
    (0.088, -0.470, -0.004),  # l_knee
    (-0.088, -0.470, -0.004),  # r_knee
    (0.000, 0.250, -0.004),   # spine2
    (0.080, -0.880, -0.040),  # l_ankle
    (-0.080, -0.880, -0.040),  # r_ankle
    (0.000, 0.305, 0.022),    # spine3
    (0.100, -0.935, 0.080),   # l_foot
    (-0.100, -0.935, 0.080),  # r_foot
    (0.000, 0.520, -0.012),   # neck
    (0.075, 0.425, -0.006),   # l_collar
    (-0.075, 0.425, -0.006),  # r_collar
    (0.000, 0.600, 0.030),    # head
    (0.175, 0.460, -0.018),   # l_shoulder
    (-0.175, 0.460, -0.018),  # r_shoulder
    (0.440, 0.445, -0.040),   # l_elbow
    (-0.440, 0.445, -0.040),  # r_elbow
    (0.700, 0.450, -0.045),   # l_wrist
    (-0.700, 0.450, -0.045),  # r_wrist
    (0.785, 0.440, -0.055),   # l_hand
    (-0.785, 0.440, -0.055),  # r_hand
)


# Shorter bones make the skeleton degenerate: scale, heights and the physics' inertias divide by them.
MIN_BONE_M = 1e-3


@dataclass(frozen=True)
class Skeleton:
    parents: tuple[int, ...]
    rest_joints: np.ndarray  # (24, 3), root at the origin
    name: str = "default-adult"

    @property
    def rest_feet(self) -> np.ndarray:
        """Rest positions of the left and right foot joints relative to the root, (2, 3)."""
        return self.rest_joints[[LEFT_FOOT, RIGHT_FOOT]].copy()

    @property
    def floor_y(self) -> float:
        """Floor height relative to the root: the lower of the two rest feet."""
        return float(self.rest_joints[[LEFT_FOOT, RIGHT_FOOT], 1].min())

    @property
    def bone_offsets(self) -> np.ndarray:
        offsets = np.zeros_like(self.rest_joints)
        for i, p in enumerate(self.parents):
            if p >= 0:
                offsets[i] = self.rest_joints[i] - self.rest_joints[p]
        return offsets

    def to_dict(self) -> dict:
        return {"name": self.name, "parents": list(self.parents),
                "rest_joints": [[round(float(v), 6) for v in row] for row in self.rest_joints]}

    def fingerprint(self) -> str:
        """sha256 of the canonical JSON, to tell whether two skeletons are the same."""
        payload = json.dumps({"parents": list(self.parents),
                              "rest_joints": np.round(self.rest_joints.astype(np.float64), 6).tolist()},
                             sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()

    def same_as(self, other: "Skeleton") -> bool:
        return self.fingerprint() == other.fingerprint()


def default_skeleton() -> Skeleton:
    return Skeleton(SMPL_PARENTS, np.array(_DEFAULT_REST, dtype=np.float32), "default-adult")


def skeleton_from_dict(data: dict, source="<dict>") -> Skeleton:
    if not isinstance(data, dict):
        raise InputError(source, None, "expected a JSON object with 'parents' and 'rest_joints'")
    for key in ("parents", "rest_joints"):
        if key not in data:
            raise InputError(source, key, "missing; a skeleton needs 'parents' (24 ints) and 'rest_joints' (24 x 3 metres)")
    parents = data["parents"]
    if not (isinstance(parents, list) and len(parents) == N_JOINTS and all(isinstance(p, int) for p in parents)):
        raise InputError(source, "parents", f"expected a list of {N_JOINTS} integers")
    if tuple(parents) != SMPL_PARENTS:
        raise InputError(source, "parents", f"expected the SMPL kinematic tree {list(SMPL_PARENTS)}, got {parents}")
    try:
        rest = np.asarray(data["rest_joints"], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(source, "rest_joints", "expected 24 rows of 3 numbers") from None
    if rest.shape != (N_JOINTS, 3):
        raise InputError(source, "rest_joints", f"expected shape (24, 3), got {rest.shape}")
    if not np.all(np.isfinite(rest)):
        raise InputError(source, "rest_joints", "expected finite numbers")
    rest = rest - rest[0]  # the model works relative to the root
    bones = np.linalg.norm(rest[1:] - rest[list(parents[1:])], axis=1)
    if bones.min() < MIN_BONE_M:
        joint = int(bones.argmin()) + 1
        raise InputError(source, "rest_joints", f"joint {joint} ({JOINT_NAMES[joint]}) is {bones.min():.4f} m from its "
                                                f"parent; expected every bone at least {MIN_BONE_M} m long")
    if not rest[[LEFT_FOOT, RIGHT_FOOT], 1].max() < 0:
        raise InputError(source, "rest_joints", "expected both feet below the pelvis (y up, metres)")
    return Skeleton(tuple(parents), rest.astype(np.float32), str(data.get("name", Path(str(source)).stem)))


def load_skeleton(path) -> Skeleton:
    return skeleton_from_dict(read_json(path, "skeleton file"), Path(path))


def resolve_skeleton(path=None) -> Skeleton:
    return default_skeleton() if path is None else load_skeleton(path)
