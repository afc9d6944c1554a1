"""Body segment table and floating-base dynamics, checked against independent paths:
finite differences of reference_runtime.body.rotations.forward_kinematics and the laws of motion."""

from __future__ import annotations

import numpy as np
import pytest

from reference_runtime.physics.inertia import segment_inertia
from reference_runtime.constants import N_JOINTS
from reference_runtime.physics.dynamics import N_DOF, ArticulatedBody, exp_so3, integrate, log_so3
from reference_runtime.body.rotations import forward_kinematics


@pytest.fixture(scope="module")
def body(skeleton):
    return ArticulatedBody(skeleton, segment_inertia(skeleton, 70.0))


@pytest.fixture(scope="module")
def configuration():
    rng = np.random.default_rng(3)
    return exp_so3(rng.normal(0, 0.4, (N_JOINTS, 3))), rng.normal(0, 0.5, 3), rng.normal(0, 1.0, N_DOF)


def test_segment_table_is_a_plausible_body(skeleton):
    inertia = segment_inertia(skeleton, 70.0)
    assert inertia.total_mass == pytest.approx(70.0)
    assert np.all(inertia.mass > 0)
    # thighs are the heaviest limb segments, about 10 kg each at 70 kg (de Leva: 14.16 %)
    assert inertia.mass[1] == pytest.approx(0.1416 * 70.0, rel=1e-3)
    assert np.all(np.linalg.eigvalsh(inertia.inertia) > 0)
    # a thigh's centre of mass lies between hip and knee, nearer the hip
    hip, knee = skeleton.rest_joints[1], skeleton.rest_joints[4]
    com = hip + inertia.com_offset[1]
    along = np.dot(com - hip, knee - hip) / np.dot(knee - hip, knee - hip)
    assert 0.3 < along < 0.5
    with pytest.raises(ValueError):
        segment_inertia(skeleton, 0.0)


def _attached_points(skeleton, rotations, root, local_points, t, qdot):
    """World positions after moving t along qdot, from the rotations module's forward kinematics."""
    new_rot, new_root = integrate(rotations, root, qdot, t)
    glob, pos = forward_kinematics(new_rot, skeleton.rest_joints.astype(np.float64), skeleton.parents, new_root)
    return pos + np.einsum("bij,bj->bi", glob, local_points), glob


def test_point_velocity_bias_and_jacobian_match_finite_differences(skeleton, body, configuration):
    rotations, root, qdot = configuration
    state = body.state(rotations, root, qdot)
    rng = np.random.default_rng(4)
    points = state.position + rng.normal(0, 0.05, (N_JOINTS, 3))
    local = np.einsum("bji,bj->bi", state.rotation, points - state.position)
    velocity, bias, jac = body.points(state, points, np.arange(N_JOINTS))

    eps = 1e-5
    plus, _ = _attached_points(skeleton, rotations, root, local, eps, qdot)
    minus, _ = _attached_points(skeleton, rotations, root, local, -eps, qdot)
    assert np.abs((plus - minus) / (2 * eps) - velocity).max() < 1e-6
    assert np.abs(np.einsum("nai,i->na", jac, qdot) - velocity).max() < 1e-12
    # with qddot = 0 (qdot constant along the exponential map) the acceleration is Jdot qdot
    h = 1e-4
    plus, _ = _attached_points(skeleton, rotations, root, local, h, qdot)
    minus, _ = _attached_points(skeleton, rotations, root, local, -h, qdot)
    here, _ = _attached_points(skeleton, rotations, root, local, 0.0, qdot)
    assert np.abs((plus - 2 * here + minus) / h ** 2 - bias).max() < 1e-3 * max(1.0, np.abs(bias).max())


def test_angular_velocities_match_finite_differences(skeleton, body, configuration):
    rotations, root, qdot = configuration
    state = body.state(rotations, root, qdot)
    eps = 1e-6
    local = np.zeros((N_JOINTS, 3))
    _, glob_plus = _attached_points(skeleton, rotations, root, local, eps, qdot)
    _, glob_minus = _attached_points(skeleton, rotations, root, local, -eps, qdot)
    omega_fd = log_so3(glob_plus @ np.swapaxes(glob_minus, 1, 2)) / (2 * eps)
    jw = body.angular_jacobian(state, np.arange(N_JOINTS))
    assert np.abs(omega_fd - state.omega).max() < 1e-5
    assert np.abs(np.einsum("nai,i->na", jw, qdot) - state.omega).max() < 1e-12


def test_mass_matrix_gives_the_kinetic_energy_of_the_finite_difference_motion(skeleton, body, configuration):
    rotations, root, qdot = configuration
    state = body.state(rotations, root, qdot)
    mass, _ = body.mass_matrix_and_bias(state)
    assert np.abs(mass - mass.T).max() < 1e-10
    assert np.linalg.eigvalsh(mass).min() > 0
    inertia = body.inertia
    eps = 1e-6
    coms = [_attached_points(skeleton, rotations, root, inertia.com_offset, s, qdot) for s in (eps, -eps)]
    com_velocity = (coms[0][0] - coms[1][0]) / (2 * eps)
    omega = log_so3(coms[0][1] @ np.swapaxes(coms[1][1], 1, 2)) / (2 * eps)
    glob = state.rotation
    world_inertia = glob @ inertia.inertia @ np.swapaxes(glob, 1, 2)
    energy = 0.5 * np.sum(inertia.mass * np.sum(com_velocity ** 2, axis=1)) \
        + 0.5 * np.einsum("ba,bac,bc->", omega, world_inertia, omega)
    assert 0.5 * qdot @ mass @ qdot == pytest.approx(energy, rel=1e-6)


def test_free_fall_accelerates_the_centre_of_mass_at_g(body, configuration):
    rotations, root, qdot = configuration
    state = body.state(rotations, root, qdot)
    mass, bias = body.mass_matrix_and_bias(state)
    qddot = np.linalg.solve(mass, -bias)  # no contact, no torque
    com = body.centres_of_mass(state)
    _, com_bias, jc = body.points(state, com, np.arange(N_JOINTS))
    com_acc = np.einsum("nai,i->na", jc, qddot) + com_bias
    total = body.inertia.mass @ com_acc / body.inertia.total_mass
    assert total == pytest.approx([0.0, -9.81, 0.0], abs=1e-8)


def test_without_gravity_momentum_is_conserved(body, configuration):
    rotations, root, qdot = configuration
    state = body.state(rotations, root, qdot)
    mass, bias = body.mass_matrix_and_bias(state)
    _, gravity_only = body.mass_matrix_and_bias(body.state(rotations, root, np.zeros(N_DOF)))
    qddot = np.linalg.solve(mass, -(bias - gravity_only))
    com = body.centres_of_mass(state)
    _, com_bias, jc = body.points(state, com, np.arange(N_JOINTS))
    momentum_rate = body.inertia.mass @ (np.einsum("nai,i->na", jc, qddot) + com_bias)
    assert np.abs(momentum_rate).max() < 1e-8 * max(1.0, np.abs(bias).max())


def test_exp_and_log_are_inverse():
    rng = np.random.default_rng(5)
    w = rng.normal(0, 0.8, (50, 3))
    w = w[np.linalg.norm(w, axis=1) < 3.0]  # the principal logarithm: angles below pi
    assert np.abs(log_so3(exp_so3(w)) - w).max() < 1e-9
    tiny = np.full((1, 3), 1e-9)
    assert np.abs(exp_so3(tiny) - np.eye(3)).max() < 1e-8


def test_small_angle_series_and_the_plain_formula_agree_bit_for_bit():
    # exp_so3 / log_so3 skip the small-angle selections when no angle in the batch is small: the
    # rows of a batch that holds a zero rotation (the series path) equal those computed without it
    rng = np.random.default_rng(6)
    w = rng.normal(0, 0.8, (23, 3))
    mixed = np.concatenate([w, np.zeros((1, 3))])
    np.testing.assert_array_equal(exp_so3(mixed)[:23], exp_so3(w))
    np.testing.assert_array_equal(exp_so3(mixed)[23], np.eye(3))
    rotations = exp_so3(w)
    np.testing.assert_array_equal(log_so3(np.concatenate([rotations, np.eye(3)[None]]))[:23], log_so3(rotations))


def test_frame_gives_what_the_separate_calls_give(body, configuration):
    # frame() (the optimizer's one pass for joints and centres of mass, with its masks cached per
    # set of bodies) against points(), angular_jacobian() and mass_matrix_and_bias()
    rotations, root, qdot = configuration
    state = body.state(rotations, root, qdot)
    mass, bias = body.mass_matrix_and_bias(state)
    jw = body.angular_jacobian(state, np.arange(N_JOINTS))
    for bodies in (np.arange(N_JOINTS), np.array([7, 8, 20]), np.arange(N_JOINTS)):
        f_mass, f_bias, f_jw, velocity, point_bias, jac = body.frame(state, bodies)
        expected = body.points(state, state.position[bodies], bodies)
        scale = np.abs(mass).max()
        assert np.abs(f_mass - mass).max() < 1e-12 * scale and np.abs(f_bias - bias).max() < 1e-12 * np.abs(bias).max()
        np.testing.assert_array_equal(f_jw, jw)
        for got, want in zip((velocity, point_bias, jac), expected):
            assert got.shape == want.shape and np.abs(got - want).max() < 1e-12 * max(1.0, np.abs(want).max())
