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

from reference_runtime.physics.inertia import BodyInertia
from reference_runtime.constants import N_JOINTS
from reference_runtime.body.rotations import matrix_to_axis_angle
from reference_runtime.body.skeleton import Skeleton

N_DOF = 3 + 3 * N_JOINTS
GRAVITY = np.array([0.0, -9.81, 0.0])


# [v]x = v @ _SKEW reshaped: entry (a, b) is -epsilon_abc v_c (one product instead of six assignments)
_SKEW = np.zeros((3, 9))
_SKEW[2, 1], _SKEW[1, 2], _SKEW[2, 3], _SKEW[0, 5], _SKEW[1, 6], _SKEW[0, 7] = -1, 1, 1, -1, -1, 1


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x such that skew(v) @ u == cross(v, u), batched over leading axes."""
    v = np.asarray(v)
    return (v @ _SKEW).reshape(v.shape[:-1] + (3, 3))


# (a x b)_i = a_{i+1} b_{i+2} - a_{i+2} b_{i+1}: both products from one gather of each factor
_A_TERMS, _B_TERMS = np.array([1, 2, 0, 2, 0, 1]), np.array([2, 0, 1, 1, 2, 0])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis with broadcasting; np.cross's axis handling costs more than the maths here."""
    terms = a.take(_A_TERMS, axis=-1) * b.take(_B_TERMS, axis=-1)  # take: a gather without fancy indexing's overhead
    return terms[..., :3] - terms[..., 3:]


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation matrices exp([w]x), batched; Rodrigues with a series near zero."""
    w = np.asarray(w, dtype=np.float64)
    theta2 = (w * w).sum(axis=-1)[..., None, None]
    theta = np.sqrt(theta2)
    small = theta2 < 1e-12
    if small.any():
        safe = np.where(small, 1.0, theta)
        a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
        b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    else:  # the same values without the series' selections
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / (theta * theta)
    k = skew(w)
    return _EYE3 + a * k + b * (k @ k)


_EYE3 = np.eye(3)
_AXIS_SKEWS = np.concatenate([skew(e) for e in np.eye(3)])  # (9, 3): [e_0]x, [e_1]x, [e_2]x stacked
_LOG_TERMS = np.array([7, 2, 3, 5, 6, 1, 0, 4, 8])  # the skew part's entries, then the diagonal


def log_so3(r: np.ndarray) -> np.ndarray:
    """Rotation vector of rotation matrices (inverse of exp_so3), batched; stable near 0 and pi.

    From the skew part where that is well conditioned; rotations within 0.01 rad of a half turn go
    through the quaternion route of reference_runtime.body.rotations.
    """
    r = np.asarray(r, dtype=np.float64)
    flat = r.reshape(r.shape[:-2] + (9,))
    terms = flat.take(_LOG_TERMS, axis=-1)
    vee = terms[..., :3] - terms[..., 3:6]                           # r21 - r12, r02 - r20, r10 - r01
    # np.clip to [-1, 1], cheaper
    cos = np.minimum(np.maximum((terms[..., 6] + terms[..., 7] + terms[..., 8] - 1.0) / 2.0, -1.0), 1.0)
    theta = np.arccos(cos)
    sin = np.sqrt(np.maximum(1.0 - cos * cos, 0.0))
    small = theta < 1e-4
    if small.any():
        scale = np.where(small, 0.5 + theta * theta / 12.0, theta / (2.0 * np.where(small, 1.0, sin)))
    else:  # the same values without the series' selections
        scale = theta / (2.0 * sin)
    out = vee * scale[..., None]
    near_pi = theta > np.pi - 1e-2
    if near_pi.any():
        out[near_pi] = matrix_to_axis_angle(r[near_pi])
    return out


def consecutive_slice(index: np.ndarray):
    """A slice for consecutive indices (a view, far cheaper than a gather), else the indices."""
    index = np.asarray(index)
    if index.size and np.array_equal(index, np.arange(index[0], index[0] + index.size)):
        return slice(int(index[0]), int(index[0]) + index.size)
    return index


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
    w_cross_p: np.ndarray         # (24, 3) w_k x p_k, per-joint terms of the chain sums
    wdot_cross_p: np.ndarray      # (24, 3) wdot_k x p_k
    w_cross_v: np.ndarray         # (24, 3) w_k x v_k
    offset_columns: np.ndarray    # (3, 72) [p_k]x R_k laid out as Jacobian columns (k, c)
    rotation_columns: np.ndarray  # (3, 72) R_k laid out as Jacobian columns (k, c)
    chain_terms: np.ndarray       # (24, 15) w, wdot, w x p, wdot x p, w x v: summed along chains by points()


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
        depth = np.zeros(N_JOINTS, dtype=int)
        for i, p in enumerate(self.parents):
            depth[i] = 0 if p < 0 else depth[p] + 1
        self._levels = [np.nonzero(depth == d)[0] for d in range(1, depth.max() + 1)]
        self._level_parents = [(consecutive_slice(level), consecutive_slice(self._parent_index[level]))
                               for level in self._levels]
        # omega (the ancestors' w summed) and the parents' omega (strict ancestors) in one product
        strict = self._ancestor_f - np.eye(N_JOINTS)
        self._omega_masks = np.concatenate([self._ancestor_f, strict])
        self._offsets_column = self.offsets[:, :, None]
        # [b, k]: bone k (from k's parent to k) lies on the way from the root to joint b
        self._bone_chain = self._ancestor_f.copy()
        self._bone_chain[:, self._is_root] = 0.0
        # the ancestor mask repeated per Jacobian column (k, c), for each body
        self._column_mask = np.repeat(self._ancestor_f, 3, axis=1)
        # body inertia I = V diag(l) V^T = (V sqrt(l)) (V sqrt(l))^T, so a world inertia is (R V sqrt(l)) (...)^T
        eigval, eigvec = np.linalg.eigh(inertia.inertia)
        self._inertia_root = eigvec * np.sqrt(np.maximum(eigval, 0.0))[:, None, :]
        self._sqrt_mass = np.sqrt(inertia.mass)
        self._com_column = np.asarray(inertia.com_offset, dtype=np.float64)[:, :, None]
        self._sqrt_mass_column = self._sqrt_mass[:, None, None]
        self._frame_layout = None  # (bodies' bytes, their ancestor rows, their column masks) of frame()

    # -- kinematics -----------------------------------------------------------------------
    def state(self, local_rotations: np.ndarray, root_position: np.ndarray, qdot: np.ndarray) -> BodyState:
        rotation = np.empty((N_JOINTS, 3, 3))
        rotation[0] = local_rotations[0]
        for level, parent in self._level_parents:  # all joints of one tree depth at once, parents before children
            if isinstance(level, slice):
                np.matmul(rotation[parent], local_rotations[level], out=rotation[level])
            else:
                rotation[level] = rotation[parent] @ local_rotations[level]
        # each bone in world axes, then every joint as the root plus the bones on its chain (one product)
        bones = (rotation.take(self._parent_index, axis=0) @ self._offsets_column)[:, :, 0]
        position = root_position + self._bone_chain @ bones
        xi = qdot[3:].reshape(N_JOINTS, 3)
        w_rel = (rotation @ xi[:, :, None])[:, :, 0]
        w_cross_p = cross(w_rel, position)
        # chain sums of w (omega; over strict ancestors the parent's omega) and of w x p, in one product
        sums = self._omega_masks @ np.concatenate([w_rel, w_cross_p], axis=1)
        omega, omega_parent = sums[:N_JOINTS, :3], sums[N_JOINTS:, :3]
        # omega x p and w_dot = omega_parent x w
        crossed = cross(np.concatenate([omega, omega_parent]),
                        np.concatenate([position, w_rel])).reshape(2, N_JOINTS, 3)
        w_rel_dot = crossed[1]
        alpha0 = self._ancestor_f @ w_rel_dot
        root_velocity = qdot[:3].copy()
        # v_b = v_root + sum over b's chain of w_k x (p_b - p_k) = v_root + omega_b x p_b - sum_k (w_k x p_k)
        joint_velocity = root_velocity + crossed[0] - sums[:N_JOINTS, 3:]
        offset_columns = (skew(position) @ rotation).transpose(1, 0, 2).reshape(3, 3 * N_JOINTS)
        later = cross(np.concatenate([w_rel_dot, w_rel]),                # wdot x p, w x v
                      np.concatenate([position, joint_velocity])).reshape(2, N_JOINTS, 3)
        chain_terms = np.concatenate([w_rel, w_rel_dot, w_cross_p, later[0], later[1]], axis=1)
        return BodyState(rotation, position, w_rel, w_rel_dot, omega, alpha0, joint_velocity, root_velocity,
                         w_cross_p, later[0], later[1], offset_columns,
                         rotation.transpose(1, 0, 2).reshape(3, 3 * N_JOINTS), chain_terms)

    def points(self, state: BodyState, points: np.ndarray, bodies: np.ndarray):
        """Velocity, bias acceleration (Jdot qdot) and Jacobian (n, 3, 75) of world points fixed to bodies.

        Sums over a point's chain k of w_k x (x - p_k) and its derivative are written as chain sums
        (mask @ ...) of per-joint terms, so nothing of size n x 24 x 3 is formed except the Jacobian.
        """
        x = np.asarray(points, dtype=np.float64)
        return self._points(state, x, self._ancestor_f[bodies], self._column_mask[bodies][:, None, :])

    def _points(self, state: BodyState, x: np.ndarray, chains: np.ndarray, column_mask: np.ndarray):
        """points() with the bodies' ancestor rows (n, 24) and column masks (n, 1, 72) given."""
        sums = chains @ state.chain_terms                                   # every chain sum in one product
        chain_omega = sums[:, 0:3]                                          # = the body's angular velocity
        crossed = cross(sums[:, 0:6].reshape(-1, 2, 3).transpose(1, 0, 2), x)   # omega x x, omega_dot x x
        velocity = state.root_velocity + crossed[0] - sums[:, 6:9]
        bias = crossed[1] - sums[:, 9:12] + cross(chain_omega, velocity) - sums[:, 12:15]
        jac = np.empty((len(x), 3, N_DOF))
        jac[:, :, :3] = _EYE3
        # column (k, c): (R_k e_c) x (x - p_k) = [p_k]x R_k e_c - [x]x R_k e_c, zero off the chain;
        # [x]x R = sum_d x_d [e_d]x R, so all points' columns are one product of [1, x] with
        # [[p_k]x R_k; [e_d]x R_k for d = 0, 1, 2]
        lifted = np.empty((len(x), 4))
        lifted[:, 0] = 1.0
        lifted[:, 1:] = -x
        columns = np.concatenate([state.offset_columns, (_AXIS_SKEWS @ state.rotation_columns)])
        np.multiply((lifted @ columns.reshape(4, -1)).reshape(len(x), 3, 3 * N_JOINTS), column_mask,
                    out=jac[:, :, 3:])
        return velocity, bias, jac

    def angular_jacobian(self, state: BodyState, bodies: np.ndarray) -> np.ndarray:
        """(n, 3, 75) map from qdot to the world angular velocity of each body."""
        jac = np.zeros((len(bodies), 3, N_DOF))
        jac[:, :, 3:] = state.rotation_columns * self._column_mask[bodies][:, None, :]
        return jac

    def centres_of_mass(self, state: BodyState) -> np.ndarray:
        return state.position + (state.rotation @ self._com_column)[:, :, 0]

    # -- dynamics -------------------------------------------------------------------------
    def mass_matrix_and_bias(self, state: BodyState):
        """M (75, 75) and h (75,) with M qddot + h = generalised forces (gravity is in h)."""
        _, com_bias, jc = self.points(state, self.centres_of_mass(state), self._all_bodies)
        return self._mass_and_bias(state, com_bias, jc, self.angular_jacobian(state, self._all_bodies))

    def frame(self, state: BodyState, bodies: np.ndarray):
        """What one physics step needs, with one point pass for the joints and the centres of mass:
        M, h, the angular Jacobians (24, 3, 75) of all bodies, and velocity, bias acceleration and
        Jacobian of the joint positions of `bodies`."""
        n = len(bodies)
        key = np.asarray(bodies).tobytes()
        if self._frame_layout is None or self._frame_layout[0] != key:  # the masks of these bodies, once
            every = np.concatenate([bodies, self._all_bodies])
            self._frame_layout = (key, self._ancestor_f[every], self._column_mask[every][:, None, :])
        _, chains, column_mask = self._frame_layout
        points = np.concatenate([state.position.take(bodies, axis=0), self.centres_of_mass(state)])
        velocity, bias, jac = self._points(state, points, chains, column_mask)
        jw = np.empty((N_JOINTS, 3, N_DOF))
        jw[:, :, :3] = 0.0
        np.multiply(state.rotation_columns, column_mask[n:], out=jw[:, :, 3:])
        mass, h = self._mass_and_bias(state, bias[n:], jac[n:], jw)
        return mass, h, jw, velocity[:n], bias[:n], jac[:n]

    def _mass_and_bias(self, state: BodyState, com_bias, jc, jw):
        """M = G^T G with G stacking sqrt(m_b) Jc_b and S_b^T Jw_b, where S_b S_b^T is body b's world
        inertia, so one symmetric product builds it; h from the same Jacobians."""
        root = state.rotation @ self._inertia_root                         # (24, 3, 3): S_b
        stacked = np.empty((2 * N_JOINTS, 3, N_DOF))
        np.multiply(jc, self._sqrt_mass_column, out=stacked[:N_JOINTS])
        np.matmul(root.transpose(0, 2, 1), jw, out=stacked[N_JOINTS:])
        stacked = stacked.reshape(-1, N_DOF)
        mass_matrix = stacked.T @ stacked
        world_inertia = root @ root.transpose(0, 2, 1)
        rates = np.empty((N_JOINTS, 3, 2))
        rates[:, :, 0], rates[:, :, 1] = state.omega, state.alpha0
        spin, torque = (world_inertia @ rates).transpose(2, 0, 1)
        force = self.inertia.mass[:, None] * (com_bias - GRAVITY)
        torque = torque + cross(state.omega, spin)
        bias = jc.reshape(-1, N_DOF).T @ force.reshape(-1) + jw.reshape(-1, N_DOF).T @ torque.reshape(-1)
        return mass_matrix, bias


def integrate(local_rotations: np.ndarray, root_position: np.ndarray, qdot: np.ndarray, dt: float):
    """One configuration step along qdot: p + dt v, R_i exp(dt xi_i)."""
    xi = qdot[3:].reshape(N_JOINTS, 3)
    return local_rotations @ exp_so3(dt * xi), root_position + dt * qdot[:3]
