"""Physics refinement of a kinematic pose stream: one OSQP quadratic program per frame (PIP's formulation).

The physics problem per frame, over joint accelerations qddot (75), contact forces lambda and
generalised forces tau (75):
    minimise  sum_rot |qddot_i - PD(log(R_i^T R_ref_i), xi_i)|^2                joint-angle stable PD (root rotation too)
            + w_t^2 |qddot_root - PD(tran_ref - p_root, v_root - v_ref)|^2       root towards the input translation
            + w_v^2 sum_j |J_j qddot + Jdot_j qdot - (kp_v dt_v v_j - kd_v v_cur_j)|^2   joint-velocity tracking
            + sum_c (w_c max(y_c - floor, 0.005))^2 |lambda_c|^2                 contact forces, by height
            + w_virtual^2 |tau_root|^2 + w_tau^2 |tau_joints|^2                  virtual root wrench, torques
    subject to M qddot + h = sum_c J_c^T lambda_c + tau                          equation of motion
               lambda_c in the friction pyramid (mu 0.6), 0 when c does not touch
               v_next = v + dt (J qddot + Jdot qdot) within bounds per guard joint   no sliding / no sinking
then integrate semi-implicitly: qdot += dt qddot, q += dt qdot. PD(e, v) is the stable PD law
a = (kp (e - dt v) - kd v) / (1 + kd dt + kp dt^2), which holds the law at the step's end, so one
1/30 s step per frame is stable.

How the QP handed to OSQP is built (sizes for the defaults: 95 variables, 80 constraints):
  * tau is substituted (tau = M qddot + h - J^T lambda) into its cost, so the equation of motion needs
    no rows; the equality-constrained form with tau as variables took OSQP hundreds of iterations;
  * each touching joint's four points x four pyramid edges give 16 generator wrenches about the joint;
    lambda = E beta with beta >= 0 (beta in units of body weight / 16, for scaling), so the friction
    cone is 16 bound rows per force joint; a joint not touching has its beta bounded to 0;
  * the four lightest leaf bodies (toes, fingertips) follow their PD law outside the QP with free
    torques (63 of the 75 accelerations stay in the QP);
  * 3 rows per guard joint bound its next velocity (infinite bounds when inactive);
  * the arms', neck's and head's 30 accelerations (reduced_joints: no contact force acts on them)
    are minimised in closed form first (the Schur complement of the cost), so OSQP sees 65 variables
    and 59 rows. The guard rows of the hands, elbows, shoulders and head involve those accelerations;
    they are checked on the composed solution, and a frame that breaks one (a hand at the floor) is
    solved whole (whole_solves counts them). Exact either way: without those rows the reduced problem
    is the whole one's relaxation, so a solution that keeps them solves the whole problem.
  The pattern is the largest the problem can need, fixed: OSQP is set up once per stream (after each
  reset, since its adaptive rho carries over from frame to frame) and each frame only
  updated (q, l, u, Px, Ax) and warm-started from the last frame's solution. If OSQP fails, reaches
  its iteration cap or (only when a deadline is asked for) runs past the frame's deadline, the frame
  falls back to the kinematic pose and the physics state takes it.
  Results are a function of the input alone: OSQP stops on iterations, never on the clock (no time
  limit, rho adapted every fixed number of iterations, no polishing), unless `deadline_s` is set.

Facts taken from PIP's optimiser (Yi et al. 2022, read, not copied) and kept here:
  kp_a 2400, kd_a 60 (explicit); kp_v 3600, kd_v 60, weight 1, target a_des = kp_v (v_ref dt_v) - kd_v v_cur
  with dt_v = 1/60 s (it reaches v_ref in one 1/60 s step; a longer step scales it down to reach v_ref,
  not overshoot it); 20 tracked joints (0..21 without the feet); contact-force weight 10 x height above
  the floor (at least 0.005 m); virtual root force/torque weight 0.1 on the 6 root coordinates, 0.01
  on joint torques; four contact points on a 0.2 m square around a touching joint; a foot touches when
  its contact probability > 0.5 and it is within 0.03 m of the floor, any candidate joint touches when
  at or below the floor; a foot may slide at most th = -ln(min(p, 0.84999) / 0.85) m/s; its next
  height may not go below the floor; a non-foot candidate below the floor may slide at most 0.1 m/s.
Where we differ, and why (the golden sequences measure it: tests/test_physics_golden.py):
  * physics must not cost accuracy: with PIP's gains the body lags the input pose (MPJPE +0.3 to
    +1.5 cm against ground truth on the golden sequences) and drifts from the input translation.
    So the joint-angle PD is nearly deadbeat (kp 1e6, kd 2000: 94% of the error closed per step),
    the root follows the input translation (tran_hint every frame) by a stable PD law whose target
    velocity is that translation's own, and joint velocities are tracked relative to the root
    (weight 0.3), the root's velocity on its own. What physics adds then is where the input is
    implausible: no body point below the floor, touching feet held, and the root's jerk smoothed;
  * the output translation is the physics root less 0.8 of the slow part (low-passed, 0.2 s) of its
    horizontal offset from the input translation: held feet smooth the root's steps, but also hold
    it back, and over a second it drifted from the network's translation (1 s translation error
    +0.3 to +0.7 cm on walk_lw_rp_h, sit_stand_lp_h); the body's own state keeps its root;
  * a touching foot may slide foot_slide_fraction (0.8) of the input foot's own speed: held still,
    two planted feet close a loop that the input's legs do not fit, and the legs bend away from
    the input pose (+1.9 cm MPJPE on the squat);
  * the virtual root wrench weighs 0.02 (PIP 0.1): a body that cannot turn its trunk without
    pushing on the floor lags the input's root rotation (spine/head error doubled);
  * a touching foot's support is a heel-to-toe rectangle along the foot (foot_heel_m behind the
    ankle to foot_toe_m in front of the ball, foot_half_width_m either side): PIP's square around
    the foot joint (the ball of the foot) left the heel and the centre of mass behind the support,
    and a standing body settled back by a centimetre;
  * eps 1e-3 (1e-2 left enough error in the solution to double a standing body's jitter);
  * every candidate joint (not only those already under the floor) gets the no-sinking bound on its
    next height, so "no body point below the floor" holds before penetration, not after; a joint
    within 2 mm of the floor counts as touching it (the bound holds it there only to OSQP's tolerance);
  * contact forces go to the feet only by default (PIP: any of its 16 candidates under the floor);
    the other 14 candidates keep their no-sinking bounds; force_joints=PIP_CONTACT_JOINTS restores PIP
    at 16 x 16 more variables;
  * point velocity prediction includes Jdot qdot (PIP drops it), which is exact for the step;
  * the velocity targets: MobilePoser's velocity network gives, for joints j >= 1, velocities of the
    root-relative joints (world axes) and for joint 0 the root's velocity. The release hands these to
    PIP's optimiser unchanged, where they are compared with WORLD joint velocities, so every joint is
    pulled towards standing still relative to the world. We add the root velocity back
    (velocity_frame="root_relative", default); velocity_frame="world" reproduces the release.
  * the release steps PIP with dt = 1/60 s while feeding it 30 fps frames (so its body moves at half
    speed; it discards the physics translation); here each frame takes ceil(max_step_hz / fps) steps
    of 1 / (fps * steps), so time is right: one step per 30 fps frame (explicit PD at PIP's gains
    diverges at 1/30 s; the stable PD does not), half the cost of two;
  * rotations are integrated on SO(3) (local exponential map) instead of Euler angles.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp
from scipy.linalg import lapack

from reference_runtime.physics.inertia import DEFAULT_BODY_MASS_KG, segment_inertia
from reference_runtime.constants import LEFT_FOOT, N_JOINTS, RIGHT_FOOT
from reference_runtime.errors import InputError
from reference_runtime.body.skeleton import Skeleton
from reference_runtime.physics.dynamics import (N_DOF, ArticulatedBody, chain_dofs, consecutive_slice, integrate,
                                                joint_dofs, log_so3, skew)
from reference_runtime.physics.sparse import BlockPattern

# PIP's contact candidates (test_contact_joints), as SMPL indices; the feet come last.
PIP_CONTACT_JOINTS: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 9, 16, 17, 15, 18, 19, 22, 23, LEFT_FOOT, RIGHT_FOOT)
FEET: tuple[int, ...] = (LEFT_FOOT, RIGHT_FOOT)
TRACKED_VELOCITY_JOINTS: tuple[int, ...] = tuple(j for j in range(22) if j not in FEET)
VELOCITY_TARGET_HORIZON_S = 1.0 / 60.0
HORIZONTAL = slice(0, 3, 2)  # x and z (y is up)
MAX_ROOT_SPEED = 15.0   # m/s; a faster body state counts as a failed frame
MAX_JOINT_SPEED = 60.0  # rad/s per axis (about 3400 deg/s)
# statuses after which the solver may be left unusable: it is set up afresh on the next frame
_RECOVERABLE = {int(v) for v in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
                                 osqp.SolverStatus.OSQP_MAX_ITER_REACHED, osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED)}
VELOCITY_FRAMES = ("root_relative", "world")
_HORIZONTAL_MASK = np.array([1.0, 0.0, 1.0])
_FORWARD = np.array([0.0, 0.0, 1.0])  # a foot's heading when its joints are above each other
_SOLVED = {int(osqp.SolverStatus.OSQP_SOLVED), int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)}
_TIME_LIMIT = int(osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED)
ADAPTIVE_RHO_ITERATIONS = 1    # OSQP 1.x OSQP_ADAPTIVE_RHO_UPDATE_ITERATIONS: deterministic
# OSQP 1.x refuses time_limit 0 ("must be positive"); its default, 1e10 s, is a clock that never fires
NO_TIME_LIMIT_S = 1e10
_OSQP_INFTY = float(osqp.constant("OSQP_INFTY"))  # OSQP.update clips the bounds to +-this
# errors that bad problem values (not bad settings) make OSQP raise; such a frame falls back
_DATA_ERRORS = {int(osqp.SolverError.OSQP_DATA_VALIDATION_ERROR), int(osqp.SolverError.OSQP_NONCVX_ERROR),
                int(osqp.SolverError.OSQP_LINSYS_SOLVER_INIT_ERROR)}
DEADLINE_STATUS = "deadline missed"  # OSQP hit the time limit, or no time was left for this substep
DEGENERATE_STATUS = "degenerate problem"
MAX_PROBLEM_VALUE = 1e12  # beyond this a QP value can only come from absurd input (1e20 m/s velocities)


@dataclass(frozen=True)
class PhysicsSettings:
    kp_angle: float = 1.0e6
    kd_angle: float = 2000.0
    kp_velocity: float = 3600.0
    kd_velocity: float = 60.0
    velocity_weight: float = 0.3
    root_velocity_weight: float = 1.0  # the root's own velocity term (root_relative velocity frame)
    root_velocity_from_translation: bool = True  # the root's target velocity: tran_hint's change per frame
    contact_force_weight: float = 10.0
    min_contact_height_m: float = 0.005
    virtual_root_weight: float = 0.02
    torque_weight: float = 0.01
    friction_mu: float = 0.6
    # support region of a touching foot, in the foot's heading: from heel_m behind the ankle to
    # toe_m in front of the foot joint (the ball), half_width_m either side
    foot_heel_m: float = 0.04
    foot_toe_m: float = 0.05
    foot_half_width_m: float = 0.05
    contact_square_m: float = 0.2          # support square around a touching joint other than a foot
    # the root is pulled towards the kinematic translation (tran_hint) by a stable PD law of this
    # weight; 0 lets the physics integrate its own root from the first frame on
    translation_weight: float = 1.0
    kp_translation: float = 1600.0
    kd_translation: float = 80.0
    # longest physics step (1 / Hz); the PD laws are implicit (stable PD), so one step per 30 fps frame is stable
    max_step_hz: float = 30.0
    foot_contact_margin_m: float = 0.03
    contact_tolerance_m: float = 0.002     # "at or below the floor", allowing for the solver's tolerance
    contact_probability_threshold: float = 0.5
    stable_probability: float = 0.85       # at and above this a foot may not slide at all
    guard_slide_speed: float = 0.1         # m/s a non-foot joint under the floor may slide
    # a touching foot may also move at this fraction of the input's foot speed (from the input pose
    # and tran_hint of this frame and the last)
    foot_slide_fraction: float = 0.8
    # the output's horizontal translation is the physics root less drift_fraction of the slow part
    # (low-passed, time constant drift_time_s) of its horizontal offset from tran_hint: held feet
    # smooth the root's steps but make it drift from the network's translation over a second
    # (+0.4 to +0.7 cm 1 s translation error on walk_lw_rp_h and sit_stand_lp_h); 0 turns it off
    drift_time_s: float = 0.2
    drift_fraction: float = 0.8
    body_mass_kg: float = DEFAULT_BODY_MASS_KG
    # joints that may receive contact forces; each costs 16 variables and 16 bound rows in the QP
    force_joints: tuple[int, ...] = FEET
    # joints whose next position may not sink below the floor (3 rows each)
    guard_joints: tuple[int, ...] = PIP_CONTACT_JOINTS
    # leaf bodies so light (toes 0.13 kg, fingertips 0.08 kg of 75 kg) that they follow their PD law
    # outside the QP with free torques; this takes 12 of the 75 accelerations out of the dense QP
    kinematic_leaves: tuple[int, ...] = (10, 11, 22, 23)
    # joints (arms, neck and head: no contact force acts on them) whose accelerations are minimised
    # in closed form before OSQP sees the problem (a Schur complement of the cost); their no-sinking
    # rows are checked on the result, and only a frame that breaks one is solved whole. Exact either
    # way; OSQP's dense block goes from 95 to 65 variables. () solves the whole problem every frame.
    reduced_joints: tuple[int, ...] = (12, 13, 14, 15, 16, 17, 18, 19, 20, 21)
    # OSQP: a frame whose QP needs more than max_iter iterations falls back. No wall-clock limit by
    # default, so the same input gives the same bytes however loaded the machine is.
    max_iter: int = 400
    # optional per-frame wall-clock budget (s) for the frame's QP updates and solves, all substeps
    # together; a frame that runs past it falls back and is flagged. Makes results load-dependent.
    deadline_s: float | None = None
    eps_abs: float = 1e-3   # accelerations in rad/s^2 and m/s^2, forces in body weight / 16
    eps_rel: float = 1e-3
    rho: float = 10.0       # fewest iterations on the walking benchmark among 0.1 .. 30
    # OSQP 1.x adaptive_rho 1 = "every adaptive_rho_interval iterations" (2 would be time-based)
    adaptive_rho_interval: int = 25
    scaling: int = 2        # Ruiz passes; re-run on every matrix update, and 2 also converge fastest here
    check_termination: int = 5
    alpha: float = 1.6


@dataclass
class PhysicsResult:
    pose: np.ndarray      # (24, 3, 3) local rotations, root = global root rotation
    tran: np.ndarray      # (3,) root position
    fell_back: bool       # True when this frame is the kinematic pose (QP failed, or ran past the deadline)
    solve_ms: float       # wall time of this frame's OSQP update + solve (all its substeps), ms
    status: str           # OSQP status, or "initialised" on the first frame
    contacts: tuple[int, ...] = field(default_factory=tuple)  # joints that received contact forces
    deadline_missed: bool = False  # fell back because the frame ran past settings.deadline_s


def _plausible(qdot: np.ndarray) -> bool:
    """A body state a person can have: finite, the root slower than MAX_ROOT_SPEED and every joint
    turning slower than MAX_JOINT_SPEED."""
    root = qdot[:3]
    return bool(np.isfinite(qdot).all() and np.sqrt(root.dot(root)) < MAX_ROOT_SPEED
                and np.abs(qdot[3:]).max() < MAX_JOINT_SPEED)


def _abs_max(values: np.ndarray) -> float:
    """max |values| without the temporary, NaN where any value is NaN."""
    return max(values.max(), -values.min())


def _relative_to_root(rows: np.ndarray) -> np.ndarray:
    """Rows of the tracked joints (the root first) less the root's row, the root's row kept."""
    out = rows - rows[:1]
    out[0] = rows[0]
    return out


def _check(name: str, value, shape) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise InputError(None, name, f"expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InputError(None, name, "contains NaN or Inf")
    return arr


class PhysicsOptimizer:
    """Per-frame physics refinement with reset(), step(...) -> PhysicsResult, and counters frames / fallbacks.

    step(pose_local (24, 3, 3), joint_velocity (24, 3) m/s (velocity network output x VEL_SCALE),
    contact_prob (2,) sigmoid probabilities, tran_hint (3,) or None). tran_hint places the body on
    the first frame (after a reset); on later frames the root follows it (keeping the offset by which
    the body was lifted out of the floor), or integrates on its own where it is None. floor_y is in the frame
    of the translation (default: the skeleton's floor, for a translation that starts at 0).
    """

    def __init__(self, skeleton: Skeleton, fps: float = 60.0, floor_y: float | None = None,
                 settings: PhysicsSettings | None = None, velocity_frame: str = "root_relative"):
        if velocity_frame not in VELOCITY_FRAMES:
            raise ValueError(f"velocity_frame must be one of {VELOCITY_FRAMES}, got {velocity_frame!r}")
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.skeleton = skeleton
        self.settings = settings or PhysicsSettings()
        # the PD laws are implicit, so any step is stable; a stream slower than max_step_hz takes
        # several steps per frame
        self.substeps = int(np.ceil(float(fps) ** -1 * self.settings.max_step_hz - 1e-9))
        self.dt = 1.0 / (float(fps) * self.substeps)
        self.floor_y = skeleton.floor_y if floor_y is None else float(floor_y)
        self.velocity_frame = velocity_frame
        if self.settings.deadline_s is not None and not self.settings.deadline_s > 0:
            raise ValueError(f"deadline_s must be positive or None, got {self.settings.deadline_s}")
        with np.errstate(invalid="ignore", divide="ignore"):  # checked just below
            inertia = segment_inertia(skeleton, self.settings.body_mass_kg)
        bad = [i for i in range(N_JOINTS) if not (np.isfinite(inertia.inertia[i]).all()
                                                  and np.isfinite(inertia.com_offset[i]).all())]
        if bad or not np.isfinite(inertia.mass).all():
            # zero-length segments have no inertia; the mass matrix would be singular
            raise InputError(None, "skeleton", f"degenerate for physics: body segments {bad} have zero length "
                                               "(joints at the same position)")
        self.body = ArticulatedBody(skeleton, inertia)
        self._build_problem()
        self.reset()

    # -- problem structure (once) -----------------------------------------------------------
    def _build_problem(self) -> None:
        s = self.settings
        parents = self.skeleton.parents
        self.force_joints = tuple(s.force_joints)
        self.guard_joints = tuple(s.guard_joints)
        for joint in s.kinematic_leaves:
            if joint in parents:
                raise ValueError(f"kinematic_leaves: joint {joint} has children; only leaf bodies can leave the QP")
        if set(s.reduced_joints) & (set(s.kinematic_leaves) | {0}):
            raise ValueError("reduced_joints: not the root, nor a kinematic leaf")
        self._leaf_dofs = np.array(sorted(d for j in s.kinematic_leaves for d in joint_dofs(j)), dtype=np.int64)
        reduced = np.array(sorted(d for j in s.reduced_joints for d in joint_dofs(j)), dtype=np.int64)
        # the cost's accelerations: those OSQP keeps first, then the reduced ones
        self._qp_dofs = np.concatenate([np.setdiff1d(np.arange(N_DOF), np.concatenate([self._leaf_dofs, reduced])),
                                        reduced])
        self.n_kept = self._qp_dofs.size - reduced.size
        self._qp_column = np.full(N_DOF, -1)
        self._qp_column[self._qp_dofs] = np.arange(self._qp_dofs.size)
        self.n_acc = self._qp_dofs.size
        n_force = len(self.force_joints)
        self.n_beta = 16 * n_force
        self.n_var = self.n_acc + self.n_beta
        n_guard_rows = 3 * len(self.guard_joints)
        self.n_con = self.n_beta + n_guard_rows

        # friction pyramid edges: |fx|, |fz| <= mu fy / sqrt(2) is the cone spanned by these 4 rays
        c = s.friction_mu / np.sqrt(2.0)
        self._edges = np.array([[c, 1, c], [c, 1, -c], [-c, 1, c], [-c, 1, -c]]).T          # (3, 4)
        half = s.contact_square_m / 2.0
        self._square = np.array([[-half, 0, -half], [half, 0, -half], [-half, 0, half], [half, 0, half]])
        # wrench about the joint from the 16 (point, edge) generators: [force; moment].
        # beta is measured in units of a sixteenth of body weight so that it is of the same order as
        # the accelerations; badly scaled variables cost ADMM many iterations
        self._force_unit = self.body.inertia.total_mass * 9.81 / 16.0
        self._ankles = np.array([parents[j] for j in self.force_joints], dtype=np.int64)
        self._is_foot = np.array([j in FEET for j in self.force_joints], dtype=bool)
        self._beta_gram = self._force_unit ** 2 * np.kron(np.eye(4), self._edges.T @ self._edges)  # (16, 16)
        # generator (point i, edge j) is column 4 i + j: its force, and the map from a point to its 4 moments
        self._generator_forces = self._force_unit * np.tile(self._edges, 4)                     # (3, 16)
        self._moment_map = self._force_unit * np.concatenate([-skew(e).T for e in self._edges.T], axis=1)  # (3, 12)
        self._side_turn = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
        self._side_sign = np.array([1.0, -1.0, 1.0, -1.0])[None, :, None]
        self._square_points = np.broadcast_to(self._square, (len(self.force_joints), 4, 3)).copy()
        self._foot_force_joints = np.array(self.force_joints, dtype=np.int64)[self._is_foot]
        self._foot_ankles = self._ankles[self._is_foot]
        self._any_foot, self._all_feet = bool(self._is_foot.any()), bool(self._is_foot.all())
        tau_weights = np.full(N_DOF, s.torque_weight ** 2)
        tau_weights[:6] = s.virtual_root_weight ** 2
        self._tau_sqrt_weights = np.sqrt(tau_weights[self._qp_dofs])

        # tau = M qddot + h - B beta is substituted into its cost, so the equation of motion needs no
        # rows of its own; that leaves a dense (qddot, beta) cost block and a few bound rows, which
        # OSQP solves in far fewer iterations than the badly scaled equality-constrained form.
        P = BlockPattern((self.n_var, self.n_var), upper_triangular=True)
        P.add(np.arange(self.n_var), np.arange(self.n_var))  # the whole upper triangle
        A = BlockPattern((self.n_con, self.n_var))
        self._a_beta = A.add_entries(np.arange(self.n_beta), self.n_acc + np.arange(self.n_beta))
        # one entry list for all guard rows, with the (guard, axis, dof) each value is gathered from;
        # a joint's position moves with the root translation and its ancestors' rotations only
        guard_row0 = self.n_beta
        rows, cols, gather = [], [], []
        for i, joint in enumerate(self.guard_joints):
            chain = chain_dofs(parents, parents[joint])
            for axis in range(3):
                rows.append(np.full(chain.size, guard_row0 + 3 * i + axis))
                cols.append(self._qp_column[chain])
                gather.append(np.stack([np.full(chain.size, i), np.full(chain.size, axis), chain]))
        self._a_guard = A.add_entries(np.concatenate(rows), np.concatenate(cols))
        self._guard_gather = tuple(np.concatenate(gather, axis=1))
        self._guard_is_foot = np.array([j in FEET for j in self.guard_joints])
        self._guard_foot_side = np.array([FEET.index(j) if j in FEET else 0 for j in self.guard_joints])
        chains = []
        for foot in FEET:
            chain, k = [], foot
            while parents[k] >= 0:
                chain.insert(0, k)
                k = parents[k]
            chains.append(chain)
        # (depth, 2): the joints below the root on the way to each foot, level by level
        self._feet_chains = np.array(chains).T if len(chains[0]) == len(chains[1]) else None
        if self._feet_chains is not None:
            self._feet_offsets = [self.body.offsets[joints][:, :, None] for joints in self._feet_chains]
        self._guard_rows = slice(guard_row0, guard_row0 + n_guard_rows)
        self._beta_rows = slice(0, self.n_beta)
        self._P_matrix, self._A_matrix = P.build(), A.build()
        A.set(self._a_beta, np.ones(self.n_beta))
        self._point_joints = np.array(sorted(set(self.guard_joints) | set(TRACKED_VELOCITY_JOINTS) | set(self.force_joints)))
        self._point_index = {j: i for i, j in enumerate(self._point_joints)}
        self._track_weights = np.repeat(np.where(np.array(TRACKED_VELOCITY_JOINTS) == 0, s.root_velocity_weight,
                                                 s.velocity_weight), 3)
        self._qp_rot = self._qp_column[np.setdiff1d(np.arange(3, N_DOF), self._leaf_dofs)]
        self.solver: osqp.OSQP | None = None
        # per-frame index work done once: the rows of the point pass, the index grids, the cost's
        # constant part, and where each changing value lands in OSQP's data arrays
        self._track_joints = np.array(TRACKED_VELOCITY_JOINTS)
        self._track_rows = np.array([self._point_index[j] for j in TRACKED_VELOCITY_JOINTS])
        self._force_array = np.array(self.force_joints, dtype=np.int64)
        self._force_rows = np.array([self._point_index[j] for j in self.force_joints], dtype=np.int64)
        self._force_foot_side = np.array([FEET.index(j) if j in FEET else 0 for j in self.force_joints], dtype=np.int64)
        self._guard_array = np.array(self.guard_joints, dtype=np.int64)
        self._guard_rows_index = np.array([self._point_index[j] for j in self.guard_joints], dtype=np.int64)
        self._hessian_base = np.zeros((self.n_var, self.n_var))
        self._hessian_base[self._qp_rot, self._qp_rot] = 1.0
        self._root_diagonal = (np.arange(3), np.arange(3))
        self._lower = np.zeros(self.n_con)
        self._upper = np.zeros(self.n_con)
        P_csc = self._P_matrix
        self._p_flat = P_csc.indices * self.n_var + np.repeat(np.arange(self.n_var), np.diff(P_csc.indptr))
        self._a_data = A.data()
        self._a_guard_positions = A.positions(self._a_guard)
        # the reduced problem OSQP solves every frame: variables kept accelerations and betas, rows
        # the betas' and those of the guards whose chains hold no reduced joint (the others are checked)
        reduced_cols = np.arange(self.n_kept, self.n_acc)
        self._keep_vars = np.setdiff1d(np.arange(self.n_var), reduced_cols)
        checked = np.array([np.isin(self._qp_column[chain_dofs(parents, parents[j])], reduced_cols).any()
                            for j in self.guard_joints], dtype=bool)
        self._checked_guards = np.nonzero(checked)[0]
        self._keep_rows = np.concatenate([np.arange(self.n_beta),
                                          (guard_row0 + 3 * np.nonzero(~checked)[0][:, None] + np.arange(3)).reshape(-1)])
        self._checked_rows = (guard_row0 + 3 * self._checked_guards[:, None] + np.arange(3)).reshape(-1)
        positions = self._A_matrix.copy()
        positions.data = np.arange(1.0, positions.nnz + 1.0)  # 1-based: no position reads as an explicit zero
        kept_a = positions[self._keep_rows][:, self._keep_vars].tocsc()
        kept_a.sort_indices()
        self._a_kept_positions = kept_a.data.astype(np.int64) - 1
        kept_a.data = np.ones(kept_a.nnz)
        self._A_kept = kept_a
        n_x = self._keep_vars.size
        self._P_kept = sp.csc_matrix(np.triu(np.ones((n_x, n_x))))
        self._P_kept.sort_indices()
        self._p_kept_flat = self._P_kept.indices * n_x + np.repeat(np.arange(n_x), np.diff(self._P_kept.indptr))
        self._full_solver: osqp.OSQP | None = None
        self._build_frame_constants()

    def _build_frame_constants(self) -> None:
        """What each frame would otherwise recompute: the laws' constant denominators, the cost's
        base with the root's translation weight, and flat gather indices for the frame's values."""
        s, dt = self.settings, self.dt
        self._pd_denominator = 1.0 + s.kd_angle * dt + s.kp_angle * dt * dt
        self._translation_denominator = 1.0 + s.kd_translation * dt + s.kp_translation * dt * dt
        self._track_gain = min(1.0, 1.0 / (s.kd_velocity * dt))
        self._velocity_kp_horizon = s.kp_velocity * VELOCITY_TARGET_HORIZON_S
        # PD accelerations (of the 72 rotations) in QP order: the QP's first 3 are the root translation
        # (sorted dofs; no leaf nor reduced joint owns them)
        self._pd_qp = self._qp_dofs[3:] - 3
        self._pd_leaf = self._leaf_dofs - 3
        self._hessian_translation = self._hessian_base.copy()
        self._hessian_translation[self._root_diagonal] += s.translation_weight ** 2
        self._drift_alpha = 1.0 - np.exp(-self.dt * self.substeps / s.drift_time_s) if s.drift_time_s > 0 else 0.0
        # the guards' A values dt J[guard, axis, dof], gathered from the point Jacobians' flat array
        guard, axis, dof = self._guard_gather
        self._guard_jac_flat = (self._guard_rows_index[guard] * 3 + axis) * N_DOF + dof
        self._checked_points = self._guard_rows_index[self._checked_guards]
        self._force_heights = 3 * self._force_array + 1   # flat indices of y in (24, 3) positions
        self._guard_heights = 3 * self._guard_array + 1
        # the reduced P's upper triangle, as entries of the whole (n_var, n_var) cost
        n_x = self._keep_vars.size
        rows, cols = np.divmod(self._p_kept_flat, n_x)
        self._p_kept_in_full = self._keep_vars[rows] * self.n_var + self._keep_vars[cols]
        self._red = slice(self.n_kept, self.n_acc)
        self._kept_dofs = consecutive_slice(self._qp_dofs[:self.n_kept])  # consecutive by default: views, not gathers
        self._reduced_dofs = consecutive_slice(self._qp_dofs[self.n_kept:])

    def _generators(self, points: np.ndarray) -> np.ndarray:
        """(n, 6, 16) wrenches about each joint of the 16 (point, pyramid edge) unit forces; points (n, 4, 3)
        relative to the joint."""
        n = len(points)
        out = np.empty((n, 6, 16))
        out[:, :3] = self._generator_forces
        # p x e = -[e]x p for the four edges e at once: one product per support point
        out[:, 3:] = (points.reshape(-1, 3) @ self._moment_map).reshape(n, 16, 3).transpose(0, 2, 1)
        return out

    def _support_points(self, position: np.ndarray) -> np.ndarray:
        """(n, 4, 3) support points of the force joints relative to each: feet a heel-to-toe rectangle
        along the foot's heading (the foot joint is the ball of the foot, so a square centred on it
        would leave the heel and the centre of mass behind the support), other joints PIP's square."""
        s = self.settings
        if not self._any_foot:
            return self._square_points.copy()
        ahead = position.take(self._foot_force_joints, axis=0) - position.take(self._foot_ankles, axis=0)
        ahead *= _HORIZONTAL_MASK
        length = np.sqrt((ahead * ahead).sum(axis=1, keepdims=True))
        if (length > 1e-6).all():
            forward = ahead / length
        else:
            forward = np.where(length > 1e-6, ahead / np.maximum(length, 1e-6), _FORWARD)
        side = forward @ self._side_turn * s.foot_half_width_m                     # (f_z, 0, -f_x)
        # toe, toe, heel, heel along the foot; left, right, left, right across it
        along = np.empty((len(forward), 4))
        along[:, :2] = s.foot_toe_m
        along[:, 2:] = -(length + s.foot_heel_m)
        feet = along[:, :, None] * forward[:, None, :] + self._side_sign * side[:, None, :]
        if self._all_feet:
            return feet
        points = self._square_points.copy()
        points[self._is_foot] = feet
        return points

    @property
    def problem_size(self) -> dict:
        """Variables, constraints and non-zeros of the fixed QP pattern (for reports)."""
        return {"variables": self.n_var, "constraints": self.n_con,
                "P_nnz": int(self._P_matrix.nnz), "A_nnz": int(self._A_matrix.nnz),
                "osqp_variables": int(self._keep_vars.size), "osqp_constraints": int(self._keep_rows.size),
                "reduced_joints": list(self.settings.reduced_joints),
                "force_joints": list(self.force_joints), "guard_joints": list(self.guard_joints)}

    def _new_solver(self, values: dict, full: bool) -> osqp.OSQP:
        s = self.settings
        solver = osqp.OSQP()
        P = (self._P_matrix if full else self._P_kept).copy()
        A = (self._A_matrix if full else self._A_kept).copy()
        P.data = values["Px"]
        A.data = values["Ax"]
        n = A.shape[0]
        # no clock by default; the deadline, when asked for, is set before each solve to what is
        # left of the frame's budget
        solver.setup(P, np.zeros(P.shape[0]), A, -np.ones(n), np.ones(n), verbose=False, polishing=False,
                     warm_starting=True, eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=s.max_iter,
                     time_limit=NO_TIME_LIMIT_S, check_termination=s.check_termination, rho=s.rho, alpha=s.alpha,
                     adaptive_rho=ADAPTIVE_RHO_ITERATIONS, adaptive_rho_interval=s.adaptive_rho_interval,
                     scaling=s.scaling)
        return solver

    # -- state ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the body's state; the next step starts from its kinematic input."""
        self.rotations: np.ndarray | None = None
        self.root = np.zeros(3)
        self._tran_offset = np.zeros(3)
        self._drift = np.zeros(3)
        self._feet_ref: np.ndarray | None = None
        self._last_hint: np.ndarray | None = None
        self._feet_speed = np.zeros(2)
        self.qdot = np.zeros(N_DOF)
        self.frames = 0
        self.fallbacks = 0
        self.whole_solves = 0  # QPs solved whole because the reduced solution broke a checked guard row
        self.solve_times_ms: list[float] = []
        self.statuses: dict[str, int] = {}
        self.iterations: list[int] = []
        self.solve_cpu_times_ms: list[float] = []  # the same, as this thread's CPU time (immune to other load)
        self.stage_ms: list[float] = []      # wall time of each step() after the first, ms
        self.stage_cpu_ms: list[float] = []  # the same, this thread's CPU time
        self._warm_x: np.ndarray | None = None
        self._warm_y: np.ndarray | None = None
        # a fresh solver too: its adaptive rho carries over between frames, so a reset stream would
        # otherwise not repeat the bytes of a fresh one
        self.solver = None
        self._full_solver = None
        self._full_warm: tuple[np.ndarray, np.ndarray] | None = None

    def _reference_feet(self, pose, tran):
        """(2, 3) positions of the feet of the kinematic input, or None without a translation."""
        if tran is None or not self.settings.foot_slide_fraction:
            return None
        if self._feet_chains is None:
            return self.body.state(pose, tran, np.zeros(N_DOF)).position[list(FEET)]
        rotation, position = pose[0], tran
        last = len(self._feet_chains) - 1
        for depth, joints in enumerate(self._feet_chains):  # both legs one joint at a time: far cheaper than the whole body
            position = position + (rotation @ self._feet_offsets[depth])[:, :, 0]
            if depth < last:  # the feet's own rotations move no foot position
                rotation = rotation @ pose[joints]
        return position

    def _sync_to(self, pose, root, root_velocity, tran_ref=None) -> None:
        """Take the kinematic state, lifted out of the floor (starting inside it would make the first
        frames fling the body up to satisfy the no-sinking bounds); the root then keeps its offset
        from the kinematic translation tran_ref."""
        self.rotations = pose.copy()
        self.root = np.asarray(root, dtype=np.float64).copy()
        self.qdot[:3] = root_velocity
        state = self.body.state(self.rotations, self.root, np.zeros(N_DOF))
        lowest = state.position[list(self.guard_joints), 1].min() if self.guard_joints else self.floor_y
        self.root[1] += max(0.0, self.floor_y - lowest)
        self._tran_offset = np.zeros(3) if tran_ref is None else self.root - tran_ref
        self._drift = np.zeros(3)  # the new offset takes whatever drift there was

    # -- one frame --------------------------------------------------------------------------
    def step(self, pose_local, joint_velocity, contact_prob, tran_hint=None) -> PhysicsResult:
        start, start_cpu = time.perf_counter(), time.thread_time()
        result = self._step(pose_local, joint_velocity, contact_prob, tran_hint)
        if result.status != "initialised":  # the whole stage: dynamics, QP, every substep
            self.stage_ms.append((time.perf_counter() - start) * 1e3)
            self.stage_cpu_ms.append((time.thread_time() - start_cpu) * 1e3)
        return result

    def _step(self, pose_local, joint_velocity, contact_prob, tran_hint) -> PhysicsResult:
        pose_ref = _check("pose_local", pose_local, (N_JOINTS, 3, 3))
        velocity_ref = _check("joint_velocity", joint_velocity, (N_JOINTS, 3))
        contact = _check("contact_prob", contact_prob, (2,))
        probabilities = contact.tolist()
        if min(probabilities) < 0 or max(probabilities) > 1:
            raise InputError(None, "contact_prob", "expected probabilities in [0, 1] (apply the sigmoid to logits)")
        hint = None if tran_hint is None else _check("tran_hint", tran_hint, (3,))
        self.frames += 1

        if self.rotations is None:
            self._sync_to(pose_ref, np.zeros(3) if hint is None else hint, velocity_ref[0], hint)
            self.qdot[3:] = 0.0
            return PhysicsResult(pose_ref.copy(), self.root.copy(), False, 0.0, "initialised")

        # the kinematic feet's own speed (from the input pose and translation): a foot may slide a
        # fraction of it, so holding it never fights the input pose by more than the rest
        feet_ref = self._reference_feet(pose_ref, hint)
        if feet_ref is not None and self._feet_ref is not None:
            moved = feet_ref - self._feet_ref
            self._feet_speed = np.sqrt((moved * moved).sum(axis=1)) / (self.dt * self.substeps)
        self._feet_ref = feet_ref
        targets = velocity_ref.copy()
        if self.velocity_frame == "root_relative":
            if hint is not None and self._last_hint is not None and self.settings.root_velocity_from_translation:
                # the root's target velocity is that of the translation it tracks (the network's
                # translation is not the integral of its root velocity output)
                targets[0] = (hint - self._last_hint) / (self.dt * self.substeps)
            targets[1:] += targets[0]
        self._last_hint = hint
        frame_ms = 0.0
        deadline_ms = None if self.settings.deadline_s is None else self.settings.deadline_s * 1e3
        for _ in range(self.substeps):
            budget_ms = None if deadline_ms is None else deadline_ms - frame_ms
            x, status, solve_ms, contacts = self._solve(pose_ref, targets, contact, budget_ms, hint)
            frame_ms += solve_ms
            if x is not None:
                qdot = self.qdot + self.dt * x
                if not _plausible(qdot):  # e.g. wildly inconsistent input frames
                    x, status = None, "diverged"
            self.solve_times_ms.append(solve_ms)
            self.statuses[status] = self.statuses.get(status, 0) + 1
            if x is None:
                # the kinematic pose, and the body takes it as its state, at rest in its joints
                # (coasting on instead and snapping back next frame doubles the jump: twice the
                # jitter on the walking benchmark). The root carries on from the physics root:
                # tran_hint may have drifted from it.
                self.fallbacks += 1
                self._sync_to(pose_ref, self.root + self.dt * self.substeps * velocity_ref[0], velocity_ref[0], hint)
                self.qdot[3:] = 0.0
                missed = status == DEADLINE_STATUS
                return PhysicsResult(pose_ref.copy(), self.root.copy(), True, frame_ms, status, deadline_missed=missed)
            self.qdot = qdot
            self.rotations, self.root = integrate(self.rotations, self.root, self.qdot, self.dt)
        tran = self.root.copy()
        if hint is not None and self.settings.drift_time_s > 0:
            # only the output: the body's own state keeps its root, so its held feet stay held
            alpha = self._drift_alpha
            self._drift[HORIZONTAL] += alpha * (self.root - hint - self._tran_offset - self._drift)[HORIZONTAL]
            tran[HORIZONTAL] -= self.settings.drift_fraction * self._drift[HORIZONTAL]
        return PhysicsResult(self.rotations.copy(), tran, False, frame_ms, status, contacts)

    def _solve(self, pose_ref, velocity_targets, contact, budget_ms=None, tran_ref=None):
        """Build this frame's QP values, solve; returns (qddot (75,) or None, status, wall ms, contacts).
        budget_ms: wall time left for this solve (None: no deadline)."""
        if budget_ms is not None and budget_ms <= 0:
            return None, DEADLINE_STATUS, 0.0, ()
        try:
            return self._build_and_solve(pose_ref, velocity_targets, contact, budget_ms, tran_ref)
        except (np.linalg.LinAlgError, osqp.OSQPException) as exc:
            # values OSQP refuses (e.g. non-convex after overflow) or a singular factorisation: this
            # frame falls back, and the solver is set up afresh from the next frame's values
            if isinstance(exc, osqp.OSQPException) and not (exc.args and exc.args[0] in _DATA_ERRORS):
                raise
            self.solver, self._warm_x, self._warm_y = None, None, None
            self._full_solver, self._full_warm = None, None
            return None, DEGENERATE_STATUS, 0.0, ()

    def _build_and_solve(self, pose_ref, velocity_targets, contact, budget_ms, tran_ref):
        s = self.settings
        dt = self.dt
        state = self.body.state(self.rotations, self.root, self.qdot)
        mass, bias, ang, velocity, point_bias, jac = self.body.frame(state, self._point_joints)
        floor = self.floor_y
        qp, leaf, n_acc = self._qp_dofs, self._leaf_dofs, self.n_acc

        # joint-angle PD (all 24 rotations); the kinematic leaves take their PD acceleration directly
        # (stable PD: the law holds at the step's end, a (1 + kd dt + kp dt^2) = kp (e - dt v) - kd v,
        # which semi-implicit Euler integrates stably at any step)
        angle_error = log_so3(np.swapaxes(self.rotations, 1, 2) @ pose_ref).reshape(-1)
        xi = self.qdot[3:]
        pd = (s.kp_angle * (angle_error - dt * xi) - s.kd_angle * xi) / self._pd_denominator
        leaf_acc = pd.take(self._pd_leaf)
        gradient = np.zeros(self.n_var)
        gradient[3:n_acc] = -pd.take(self._pd_qp)  # the root translation's PD is the next term's
        if tran_ref is not None and s.translation_weight > 0:
            # the root towards the kinematic translation, the same stable PD law
            error = tran_ref + self._tran_offset - self.root
            lag = self.qdot[:3] - velocity_targets[0]
            kp, kd = s.kp_translation, s.kd_translation
            target = (kp * (error - dt * lag) - kd * lag) / self._translation_denominator
            hessian = self._hessian_translation.copy()
            gradient[:3] = -(s.translation_weight ** 2) * target
        else:
            hessian = self._hessian_base.copy()

        # joint-velocity tracking through point Jacobians: Jacobian, velocity, Jdot qdot and target of
        # each tracked joint, as one row block
        n_track = len(TRACKED_VELOCITY_JOINTS)
        track = self._track_rows
        rows = np.concatenate([jac.take(track, axis=0).reshape(n_track, -1), velocity.take(track, axis=0),
                               point_bias.take(track, axis=0), velocity_targets.take(self._track_joints, axis=0)], axis=1)
        if self.velocity_frame == "root_relative":
            # the joints' velocities relative to the root (the network's own quantity) and the root's
            # velocity as separate terms: compared in world axes, every joint would pull the root
            # towards the network's root velocity 20 times over, and the legs would bend instead
            # wherever a planted foot holds the root back
            rows = _relative_to_root(rows)
        j_track = rows[:, :3 * N_DOF].reshape(-1, N_DOF)
        v_track, bias_track, target = (rows[:, 3 * N_DOF + 3 * k:3 * N_DOF + 3 * k + 3] for k in range(3))
        # PIP's law reaches the target velocity in one 1/60 s step; a longer step may reach it, not overshoot
        desired = self._track_gain * (self._velocity_kp_horizon * target - s.kd_velocity * v_track)
        b_track = ((desired - bias_track).reshape(-1) - j_track.take(leaf, axis=1) @ leaf_acc) * self._track_weights
        j_track = j_track.take(qp, axis=1) * self._track_weights[:, None]
        hessian[:n_acc, :n_acc] += j_track.T @ j_track
        gradient[:n_acc] -= j_track.T @ b_track

        # contacts: which candidate joints touch, their force weights, and B (generalised force per beta)
        lower, upper = self._lower, self._upper
        contacts = []
        # torques and virtual root wrench: tau = M qddot - B beta + h, weighted (the kinematic
        # leaves' own torques are free: they carry a negligible inertia and nothing else)
        mass_qp = mass.take(qp, axis=0)
        scaled = np.empty((n_acc, self.n_var))
        np.multiply(mass_qp.take(qp, axis=1), self._tau_sqrt_weights[:, None], out=scaled[:, :n_acc])
        if self.force_joints:
            height = state.position.take(self._force_heights)
            touching = height <= floor + s.contact_tolerance_m
            probable = contact.take(self._force_foot_side) > s.contact_probability_threshold
            touching |= self._is_foot & probable & (height <= floor + s.foot_contact_margin_m)
            contacts = [joint for joint, touches in zip(self.force_joints, touching.tolist()) if touches]
            upper[self._beta_rows].reshape(-1, 16)[:] = np.where(touching, np.inf, 0.0)[:, None]
            weights = (s.contact_force_weight * np.maximum(height - floor, s.min_contact_height_m)) ** 2
            for i, weight in enumerate(weights.tolist()):
                cols = slice(n_acc + 16 * i, n_acc + 16 * i + 16)
                hessian[cols, cols] += weight * self._beta_gram
            generators = self._generators(self._support_points(state.position))           # (n, 6, 16)
            wrench_jac = np.concatenate([jac.take(self._force_rows, axis=0),
                                         ang.take(self._force_array, axis=0)], axis=1)           # (n, 6, 75)
            force_map = (np.swapaxes(wrench_jac, 1, 2) @ generators).transpose(1, 0, 2).reshape(N_DOF, -1)
            np.multiply(-force_map.take(qp, axis=0), self._tau_sqrt_weights[:, None], out=scaled[:, n_acc:])
        tau_offset = bias.take(qp) + mass_qp.take(leaf, axis=1) @ leaf_acc
        hessian += scaled.T @ scaled
        gradient += scaled.T @ (tau_offset * self._tau_sqrt_weights)

        # guard joints: bounds on the next velocity v + dt (J qddot + Jdot qdot)
        height = state.position.take(self._guard_heights)
        rise = (floor - height) / dt                                  # next height >= floor
        below = height <= floor
        side = np.where(self._guard_is_foot, np.maximum(np.minimum(contact.take(self._guard_foot_side),
                                                                   s.stable_probability - 1e-5), 1e-12), 1.0)
        foot_slide = (-np.log(side / s.stable_probability)
                      + s.foot_slide_fraction * self._feet_speed.take(self._guard_foot_side))
        slide = np.where(self._guard_is_foot, foot_slide, np.where(below, s.guard_slide_speed, np.inf))
        rise_cap = np.where(self._guard_is_foot, np.maximum(foot_slide, rise) + 1e-6, np.inf)
        predicted = velocity.take(self._guard_rows_index, axis=0) + dt * point_bias.take(self._guard_rows_index, axis=0)
        guard_lower = lower[self._guard_rows].reshape(-1, 3)  # views: the bounds are written in place
        guard_upper = upper[self._guard_rows].reshape(-1, 3)
        np.negative(slide, out=guard_lower[:, 0])
        guard_lower[:, 1] = rise
        guard_lower[:, 2] = guard_lower[:, 0]
        guard_upper[:, 0] = slide
        guard_upper[:, 1] = rise_cap
        guard_upper[:, 2] = slide
        guard_lower -= predicted
        guard_upper -= predicted
        self._a_data[self._a_guard_positions] = dt * jac.take(self._guard_jac_flat)

        largest = max(_abs_max(gradient), _abs_max(hessian), _abs_max(self._a_data))  # NaN if any is
        if not np.isfinite(largest) or np.isnan(lower.min()) or np.isnan(upper.max()):  # min/max: NaN if any is
            return None, "invalid problem data", 0.0, tuple(contacts)
        if largest > MAX_PROBLEM_VALUE:
            # values this large (a broken input) leave the KKT matrix numerically indefinite; OSQP's C
            # library would refuse it with a message on stderr (polluting --json output) and an error
            return None, DEGENERATE_STATUS, 0.0, tuple(contacts)

        # the reduced joints' accelerations in closed form: with H_rr z_r + H_rx x + g_r = 0 the cost
        # over x = (kept accelerations, betas) is the Schur complement; no kept row involves z_r
        keep, red = self._keep_vars, self._red
        h_rx = hessian[red].take(keep, axis=1)
        # LAPACK's own (Fortran) order, so dposv solves in place without copying its arguments
        closed = np.empty((h_rx.shape[0], h_rx.shape[1] + 1), order="F")
        closed[:, :-1] = h_rx
        closed[:, -1] = gradient[red]
        if closed.size:
            _, closed, info = lapack.dposv(np.asfortranarray(hessian[red, red]), closed,
                                           overwrite_a=1, overwrite_b=1)
            if info != 0:  # H_rr holds the reduced joints' PD identity: only absurd values make it indefinite
                raise np.linalg.LinAlgError("reduced joints' cost block not positive definite")
        reduced = dict(q=gradient.take(keep) - h_rx.T @ closed[:, -1],
                       l=lower.take(self._keep_rows), u=upper.take(self._keep_rows),
                       Px=hessian.take(self._p_kept_in_full) - (h_rx.T @ closed[:, :-1]).take(self._p_kept_flat),
                       Ax=self._a_data.take(self._a_kept_positions))
        x, y, status, solve_ms = self._run_osqp(reduced, budget_ms, full=False)
        if x is not None:
            reduced_acc = -(closed[:, :-1] @ x + closed[:, -1])
            qddot = np.empty(N_DOF)
            qddot[leaf] = leaf_acc
            qddot[self._kept_dofs] = x[:self.n_kept]
            qddot[self._reduced_dofs] = reduced_acc
            # the checked guards' next velocities: a frame that breaks one of their bounds (a hand
            # or the head at the floor) is solved whole, from this solution
            rows = self._checked_rows
            value = dt * (jac.take(self._checked_points, axis=0) @ qddot).reshape(-1)
            tolerance = s.eps_abs + s.eps_rel * np.abs(value)
            if ((value < lower.take(rows) - tolerance) | (value > upper.take(rows) + tolerance)).any():
                z = np.empty(self.n_var)
                z[keep] = x
                z[red] = reduced_acc
                left = None if budget_ms is None else budget_ms - solve_ms
                if left is not None and left <= 0:
                    return None, DEADLINE_STATUS, solve_ms, tuple(contacts)
                if self._full_warm is None:
                    self._full_warm = (z, np.zeros(self.n_con))
                else:
                    self._full_warm = (z, self._full_warm[1])
                self.whole_solves += 1
                values = dict(q=gradient, l=lower, u=upper, Px=hessian.ravel()[self._p_flat], Ax=self._a_data)
                z, y_full, status, full_ms = self._run_osqp(values, left, full=True)
                solve_ms += full_ms
                if z is None:
                    return None, status, solve_ms, tuple(contacts)
                self._full_warm = (z, y_full)
                qddot[qp] = z[:self.n_acc]
            return qddot, status, solve_ms, tuple(contacts)
        return None, status, solve_ms, tuple(contacts)

    def _run_osqp(self, values: dict, budget_ms, full: bool):
        """Update, warm-start and solve the reduced (full=False) or whole problem; returns
        (x or None, y, status, wall ms). The reduced solver starts from its last solution, the whole
        one from the reduced problem's composed solution."""
        solver = self._full_solver if full else self.solver
        if solver is None:  # set up once, on the first frame that needs it, with that frame's values
            solver = self._new_solver(values, full)
            if full:
                self._full_solver = solver
            else:
                self.solver = solver
        start, start_cpu = time.perf_counter(), time.thread_time()
        if budget_ms is not None:  # OSQP's clock covers the update and the solve
            solver.update_settings(time_limit=budget_ms / 1e3)
        # the extension's solver under osqp.OSQP, called as OSQP.update / solve call it (bounds
        # clipped to OSQP_INFTY, vectors before matrices) without the wrapper's per-call constant
        # look-ups and result namespaces (a tenth of the QP's time)
        ext = solver._solver
        ext.update_data_vec(values["q"], np.maximum(values["l"], -_OSQP_INFTY), np.minimum(values["u"], _OSQP_INFTY))
        ext.update_data_mat(values["Px"], None, values["Ax"], None)
        if full:
            ext.warm_start(self._full_warm[0], self._full_warm[1])
        elif self._warm_x is None:  # always from the last frame's solution (zeros after a reset)
            ext.warm_start(np.zeros(values["q"].size), np.zeros(values["l"].size))
        else:
            ext.warm_start(self._warm_x, self._warm_y)
        ext.solve()
        solve_ms, cpu_ms = (time.perf_counter() - start) * 1e3, (time.thread_time() - start_cpu) * 1e3
        info = ext.info
        status, status_val, iterations = info.status, info.status_val, int(info.iter)
        x, y = ext.solution.x, ext.solution.y
        x = None if x is None else x.copy()
        y = None if y is None else y.copy()
        self.solve_cpu_times_ms.append(cpu_ms)
        self.iterations.append(iterations)
        if status_val == _TIME_LIMIT:
            status = DEADLINE_STATUS
        if status_val not in _RECOVERABLE:
            if full:
                self._full_solver, self._full_warm = None, None
            else:
                self.solver, self._warm_x, self._warm_y = None, None, None
        if not (status_val in _SOLVED and x is not None and np.isfinite(x).all()):
            return None, None, status, solve_ms
        if not full:
            self._warm_x, self._warm_y = x, y
        return x, y, status, solve_ms
