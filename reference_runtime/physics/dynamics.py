"""Floating-base rigid-body dynamics of the 24-body SMPL skeleton, in numpy.

Generalised coordinates (75): root position (3, world) and one rotation per joint (24 x 3).
Rotations are parametrised by a local exponential map at the current configuration, so the
generalised velocity is
    qdot = [root linear velocity (world, 3), xi_0, ..., xi_23]
where xi_i is joint i's angular velocity relative to its parent, in body i's own frame (for the
root: the root's angular velocity in its own frame). Integrating one step: p += dt v,
R_i <- R_i exp(dt xi_i). At the expansion point the exponential map's second-order terms vanish,
so xi and its time derivative are exactly the quasi-velocities and accelerations used here.

Everything is vectorised over the tree with the 24 x 24 ancestor mask (ancestor[b, k] is True when
joint k moves body b): the world angular velocity of body b is the sum of the relative angular
velocities of its ancestors, and the velocity of a point on body b is
    v = v_root + sum_k ancestor[b, k] w_k x (x - p_k),     w_k = R_k xi_k.
The mass matrix and the bias forces come from Kane's equations over the bodies' centres of mass:
    M = sum_b m_b Jc_b^T Jc_b + Jw_b^T I_b Jw_b
    h = sum_b Jc_b^T m_b (a0_b - g) + Jw_b^T (I_b alpha0_b + w_b x I_b w_b)
with a0, alpha0 the accelerations at qddot = 0 (Jdot qdot). This equals CRBA / RNEA results for
the same model, without the recursion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..body import BodyInertia
from ..constants import N_JOINTS
from ..rotations import matrix_to_axis_angle
from ..skeleton import Skeleton

N_DOF = 3 + 3 * N_JOINTS
GRAVITY = np.array([0.0, -9.81, 0.0])


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x such that skew(v) @ u == cross(v, u), batched over leading axes."""
    v = np.asarray(v)
    out = np.zeros(v.shape[:-1] + (3, 3), dtype=v.dtype)
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis with broadcasting; np.cross's axis handling costs more than the maths here."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation matrices exp([w]x), batched; Rodrigues with a series near zero."""
    w = np.asarray(w, dtype=np.float64)
    theta2 = np.sum(w * w, axis=-1)[..., None, None]
    theta = np.sqrt(theta2)
    small = theta2 < 1e-12
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    k = skew(w)
    return np.eye(3) + a * k + b * (k @ k)


def log_so3(r: np.ndarray) -> np.ndarray:
    """Rotation vector of rotation matrices (inverse of exp_so3), batched; stable near 0 and pi."""
    return matrix_to_axis_angle(r)


def ancestor_mask(parents) -> np.ndarray:
    """(24, 24) bool: [b, k] is True when k is b or one of b's ancestors."""
    n = len(parents)
    mask = np.zeros((n, n), dtype=bool)
    for b in range(n):
        k = b
        while k >= 0:
            mask[b, k] = True
            k = parents[k]
    return mask


def joint_dofs(joint: int) -> np.ndarray:
    return np.arange(3 + 3 * joint, 6 + 3 * joint)


def chain_dofs(parents, joint: int) -> np.ndarray:
    """The generalised velocities that move joint `joint`'s body: root translation plus its ancestors' rotations."""
    chain = []
    k = joint
    while k >= 0:
        chain.append(k)
        k = parents[k]
    return np.concatenate([np.arange(3)] + [joint_dofs(k) for k in sorted(chain)])


@dataclass
class BodyState:
    """Kinematics of one configuration and velocity (world frame)."""
    rotation: np.ndarray          # (24, 3, 3) global rotations
    position: np.ndarray          # (24, 3) joint positions
    relative_omega: np.ndarray    # (24, 3) w_k = R_k xi_k, world axes
    relative_omega_dot: np.ndarray  # (24, 3) d/dt w_k at qddot = 0
    omega: np.ndarray             # (24, 3) body angular velocities
    alpha0: np.ndarray            # (24, 3) body angular accelerations at qddot = 0
    joint_velocity: np.ndarray    # (24, 3) velocities of the joint positions
    root_velocity: np.ndarray     # (3,)


class ArticulatedBody:
    """Kinematics, point Jacobians, mass matrix and bias forces of the floating-base skeleton."""

    def __init__(self, skeleton: Skeleton, inertia: BodyInertia):
        self.parents = tuple(skeleton.parents)
        self.offsets = np.asarray(skeleton.bone_offsets, dtype=np.float64)
        self.inertia = inertia
        self.ancestor = ancestor_mask(self.parents)
        self._ancestor_f = self.ancestor.astype(np.float64)
        self._parent_index = np.array([max(p, 0) for p in self.parents])
        self._is_root = np.array([p < 0 for p in self.parents])
        self._all_bodies = np.arange(N_JOINTS)

    # -- kinematics -----------------------------------------------------------------------
    def state(self, local_rotations: np.ndarray, root_position: np.ndarray, qdot: np.ndarray) -> BodyState:
        rotation = np.empty((N_JOINTS, 3, 3))
        position = np.empty((N_JOINTS, 3))
        for i, p in enumerate(self.parents):  # SMPL's order lists every parent before its children
            if p < 0:
                rotation[i] = local_rotations[i]
                position[i] = root_position
            else:
                rotation[i] = rotation[p] @ local_rotations[i]
                position[i] = position[p] + rotation[p] @ self.offsets[i]
        xi = qdot[3:].reshape(N_JOINTS, 3)
        w_rel = np.einsum("kab,kb->ka", rotation, xi)
        omega = self._ancestor_f @ w_rel
        omega_parent = np.where(self._is_root[:, None], 0.0, omega[self._parent_index])
        w_rel_dot = cross(omega_parent, w_rel)
        alpha0 = self._ancestor_f @ w_rel_dot
        root_velocity = qdot[:3].copy()
        # velocity of each joint position: only strict ancestors' rotations move it
        diff = position[:, None, :] - position[None, :, :]
        joint_velocity = root_velocity + np.einsum("bk,bka->ba", self._ancestor_f, cross(w_rel[None], diff))
        return BodyState(rotation, position, w_rel, w_rel_dot, omega, alpha0, joint_velocity, root_velocity)

    def points(self, state: BodyState, points: np.ndarray, bodies: np.ndarray):
        """Velocity, bias acceleration (Jdot qdot) and Jacobian (n, 3, 75) of world points fixed to bodies."""
        points = np.asarray(points, dtype=np.float64)
        mask = self._ancestor_f[bodies]                        # (n, 24)
        diff = points[:, None, :] - state.position[None]       # (n, 24, 3)
        velocity = state.root_velocity + np.einsum("nk,nka->na", mask, cross(state.relative_omega[None], diff))
        relative_velocity = velocity[:, None, :] - state.joint_velocity[None]
        bias = np.einsum("nk,nka->na", mask, cross(state.relative_omega_dot[None], diff)
                         + cross(state.relative_omega[None], relative_velocity))
        jac = np.zeros((len(points), 3, N_DOF))
        jac[:, :, :3] = np.eye(3)
        # column block of joint k: w = R_k e_a for each axis a, point velocity w x (x - p_k) = -[diff] R_k e_a
        block = -skew(diff) @ state.rotation[None]             # (n, 24, 3, 3)
        block *= mask[:, :, None, None]
        jac[:, :, 3:] = block.transpose(0, 2, 1, 3).reshape(len(points), 3, 3 * N_JOINTS)
        return velocity, bias, jac

    def angular_jacobian(self, state: BodyState, bodies: np.ndarray) -> np.ndarray:
        """(n, 3, 75) map from qdot to the world angular velocity of each body."""
        mask = self._ancestor_f[bodies]
        block = state.rotation[None] * mask[:, :, None, None]  # (n, 24, 3, 3)
        jac = np.zeros((len(bodies), 3, N_DOF))
        jac[:, :, 3:] = block.transpose(0, 2, 1, 3).reshape(len(bodies), 3, 3 * N_JOINTS)
        return jac

    def centres_of_mass(self, state: BodyState) -> np.ndarray:
        return state.position + np.einsum("bij,bj->bi", state.rotation, self.inertia.com_offset)

    # -- dynamics -------------------------------------------------------------------------
    def mass_matrix_and_bias(self, state: BodyState):
        """M (75, 75) and h (75,) with M qddot + h = generalised forces (gravity is in h)."""
        bodies = self._all_bodies
        com = self.centres_of_mass(state)
        _, com_bias, jc = self.points(state, com, bodies)
        jw = self.angular_jacobian(state, bodies)
        world_inertia = state.rotation @ self.inertia.inertia @ state.rotation.transpose(0, 2, 1)
        m = self.inertia.mass
        jc_flat = jc.reshape(-1, N_DOF)
        jw_flat = jw.reshape(-1, N_DOF)
        weighted_jc = (jc * m[:, None, None]).reshape(-1, N_DOF)
        inertia_jw = (world_inertia @ jw).reshape(-1, N_DOF)
        mass_matrix = jc_flat.T @ weighted_jc + jw_flat.T @ inertia_jw
        spin = (world_inertia @ state.omega[:, :, None])[:, :, 0]
        force = m[:, None] * (com_bias - GRAVITY)
        torque = (world_inertia @ state.alpha0[:, :, None])[:, :, 0] + cross(state.omega, spin)
        bias = jc_flat.T @ force.reshape(-1) + jw_flat.T @ torque.reshape(-1)
        return mass_matrix, bias

    def kinetic_energy(self, state: BodyState) -> float:
        """Sum of 1/2 m v^2 + 1/2 w^T I w over the bodies, from point velocities (independent of M)."""
        com = self.centres_of_mass(state)
        velocity, _, _ = self.points(state, com, self._all_bodies)
        world_inertia = state.rotation @ self.inertia.inertia @ state.rotation.transpose(0, 2, 1)
        linear = 0.5 * np.sum(self.inertia.mass * np.sum(velocity ** 2, axis=1))
        angular = 0.5 * np.einsum("ba,bac,bc->", state.omega, world_inertia, state.omega)
        return float(linear + angular)


def integrate(local_rotations: np.ndarray, root_position: np.ndarray, qdot: np.ndarray, dt: float):
    """One configuration step along qdot: p + dt v, R_i exp(dt xi_i)."""
    xi = qdot[3:].reshape(N_JOINTS, 3)
    return local_rotations @ exp_so3(dt * xi), root_position + dt * qdot[:3]
