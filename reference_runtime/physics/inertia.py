"""Segment masses, centres of mass and inertias of the 24 SMPL bodies, scaled to a skeleton.

Body i is the rigid segment that rotates with joint i. Mass fractions, centre-of-mass positions
and radii of gyration follow de Leva (1996, "Adjustments to Zatsiorsky-Seluyanov's segment
inertia parameters", J. Biomech. 29(9), male column). The table's trunk is split over SMPL's
pelvis / spine1 / spine2 / spine3 / collar bodies, and the head-neck segment over neck and head;
those splits, and the small leaf bodies (toes, fingers), are our choice and are marked below.

Each segment runs from a start point to an end point on the skeleton (joint positions, or for a
leaf a short extension along its parent bone, scaled with the skeleton's height). Its centre of
mass lies at `com_fraction` of the way from start to end; its inertia about the centre of mass is
that of a body of revolution about the segment axis: m (k_t L)^2 across, m (k_l L)^2 along.
At the rest pose every body frame has world axes, so these body-frame values are read directly
off the rest skeleton.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reference_runtime.constants import N_JOINTS
from reference_runtime.body.skeleton import Skeleton

DEFAULT_BODY_MASS_KG = 75.0
_REFERENCE_STATURE_SPAN = 1.535  # head joint height above the lowest rest foot of the default skeleton (m)

# body: (mass %, start, end, com fraction from start, k_transverse, k_longitudinal)
# start/end: a joint index, a tuple of joints (their mean), or ("leaf", length in m at reference size)
_SEGMENTS = {
    0: (11.17, 3, (1, 2), 0.6115, 0.583, 0.587),      # lower trunk (omphalion -> hip centres)
    3: (8.165, 3, 6, 0.50, 0.433, 0.468),              # middle trunk, lower half (our split)
    6: (8.165, 6, 9, 0.50, 0.433, 0.468),              # middle trunk, upper half (our split)
    9: (13.96, 12, 9, 0.50, 0.413, 0.465),             # upper trunk less the collars (our split)
    13: (1.00, 13, 16, 0.50, 0.30, 0.15),               # collar share of the upper trunk (our split)
    14: (1.00, 14, 17, 0.50, 0.30, 0.15),
    12: (1.20, 12, 15, 0.50, 0.309, 0.261),             # neck share of head+neck (our split)
    15: (5.74, 15, ("leaf", 0.20), 0.50, 0.309, 0.261),  # head
    1: (14.16, 1, 4, 0.4095, 0.329, 0.149),             # thigh
    2: (14.16, 2, 5, 0.4095, 0.329, 0.149),
    4: (4.33, 4, 7, 0.4459, 0.252, 0.103),              # shank
    5: (4.33, 5, 8, 0.4459, 0.252, 0.103),
    7: (1.20, 7, 10, 0.4415, 0.251, 0.124),             # foot (heel to toe base)
    8: (1.20, 8, 11, 0.4415, 0.251, 0.124),
    10: (0.17, 10, ("leaf", 0.05), 0.50, 0.25, 0.124),  # toes (our split of the foot)
    11: (0.17, 11, ("leaf", 0.05), 0.50, 0.25, 0.124),
    16: (2.71, 16, 18, 0.5772, 0.277, 0.158),           # upper arm
    17: (2.71, 17, 19, 0.5772, 0.277, 0.158),
    18: (1.62, 18, 20, 0.4574, 0.2705, 0.121),          # forearm
    19: (1.62, 19, 21, 0.4574, 0.2705, 0.121),
    20: (0.50, 20, 22, 0.79, 0.57, 0.401),              # hand (wrist to knuckles)
    21: (0.50, 21, 23, 0.79, 0.57, 0.401),
    22: (0.11, 22, ("leaf", 0.08), 0.50, 0.30, 0.15),   # fingers (our split of the hand)
    23: (0.11, 23, ("leaf", 0.08), 0.50, 0.30, 0.15),
}


@dataclass(frozen=True)
class BodyInertia:
    mass: np.ndarray          # (24,) kg
    com_offset: np.ndarray    # (24, 3) centre of mass relative to the body's joint, body frame (m)
    inertia: np.ndarray       # (24, 3, 3) inertia about the centre of mass, body frame (kg m^2)

    @property
    def total_mass(self) -> float:
        return float(self.mass.sum())


def _point(spec, rest: np.ndarray, body: int, parents, scale: float) -> np.ndarray:
    if isinstance(spec, int):
        return rest[spec]
    if spec[0] == "leaf":
        bone = rest[body] - rest[parents[body]]
        return rest[body] + bone / np.linalg.norm(bone) * spec[1] * scale
    return rest[list(spec)].mean(axis=0)


def segment_inertia(skeleton: Skeleton, total_mass: float = DEFAULT_BODY_MASS_KG) -> BodyInertia:
    """Inertial parameters of the 24 bodies for this skeleton and a body mass in kg."""
    if not total_mass > 0:
        raise ValueError(f"total_mass must be positive, got {total_mass}")
    rest = np.asarray(skeleton.rest_joints, dtype=np.float64)
    span = rest[15, 1] - skeleton.floor_y
    scale = span / _REFERENCE_STATURE_SPAN
    fractions = np.array([_SEGMENTS[i][0] for i in range(N_JOINTS)])
    mass = total_mass * fractions / fractions.sum()
    com_offset = np.zeros((N_JOINTS, 3))
    inertia = np.zeros((N_JOINTS, 3, 3))
    for i in range(N_JOINTS):
        _, start_spec, end_spec, com_fraction, k_t, k_l = _SEGMENTS[i]
        start = _point(start_spec, rest, i, skeleton.parents, scale)
        end = _point(end_spec, rest, i, skeleton.parents, scale)
        axis = end - start
        length = float(np.linalg.norm(axis))
        unit = axis / length
        com_offset[i] = start + com_fraction * axis - rest[i]
        along = np.outer(unit, unit)
        inertia[i] = mass[i] * length ** 2 * (k_t ** 2 * (np.eye(3) - along) + k_l ** 2 * along)
    return BodyInertia(mass, com_offset, inertia)
