"""The physics step: its effect on a noisy walk, physical sanity cases, fallback and input checks."""

from __future__ import annotations

import numpy as np
import pytest

from reference_runtime.comparator import metrics
from reference_runtime.errors import InputError
from reference_runtime.physics.bench import evaluate, run_benchmark, run_physics
from reference_runtime.physics.gait import global_joints, noisy_estimate, walking_sequence
from reference_runtime.physics.optimizer import PhysicsOptimizer, PhysicsSettings

# a generous iteration cap: what is tested here is the physics, and no clock decides it
UNTIMED = PhysicsSettings(max_iter=4000)


@pytest.fixture(scope="module")
def walk(skeleton):
    truth = walking_sequence(skeleton, seconds=3.0)
    estimate = noisy_estimate(truth, skeleton, seed=0)
    pose, tran, optimizer, _ = run_physics(estimate, skeleton, UNTIMED)
    return truth, estimate, pose, tran, optimizer


def test_ground_truth_walk_is_clean(skeleton, walk):
    truth = walk[0]
    _, joints = global_joints(truth.pose, truth.tran, skeleton)
    assert metrics.floor_penetration(joints, skeleton.floor_y) < 1e-6
    assert metrics.foot_skating(joints, truth.contact) < 1e-6
    speed = (truth.tran[-1, 2] - truth.tran[0, 2]) / 3.0
    assert 1.1 < speed < 1.3
    assert truth.contact.any(axis=1).all()  # always a planted foot


def test_physics_improves_the_noisy_walk(skeleton, walk):
    truth, estimate, pose, tran, optimizer = walk
    before = evaluate(estimate.pose, estimate.tran, truth, skeleton)
    after = evaluate(pose, tran, truth, skeleton)
    print("\nwithout physics", before, "\nwith physics", after,
          f"\nfallbacks {optimizer.fallbacks} of {optimizer.frames}")
    assert after["jitter_m_s3"] <= 0.75 * before["jitter_m_s3"]
    assert after["floor_penetration_cm"] <= 0.2 * before["floor_penetration_cm"]
    assert after["mpjpe_cm"] <= 1.02 * before["mpjpe_cm"]
    assert after["foot_skating_cm_per_frame"] < before["foot_skating_cm_per_frame"]
    assert optimizer.fallbacks == 0


def test_qp_is_set_up_once_with_a_fixed_pattern(skeleton, walk):
    optimizer = walk[4]
    solver = optimizer.solver
    size = optimizer.problem_size
    estimate = walk[1]
    optimizer.step(estimate.pose[5], estimate.joint_velocity[5], estimate.contact_prob[5])
    assert optimizer.solver is solver
    assert optimizer.problem_size == size
    leaf_dofs = 3 * len(optimizer.settings.kinematic_leaves)
    assert size["variables"] == 75 - leaf_dofs + 16 * len(size["force_joints"])
    assert size["constraints"] == 16 * len(size["force_joints"]) + 3 * len(size["guard_joints"])


@pytest.mark.parametrize("hinted", [True, False])
def test_standing_still_settles_on_planted_feet(skeleton, hinted):
    # the support region runs from heel to toe under each foot: PIP's squares, centred on the SMPL
    # foot joints (the balls of the feet), left the centre of mass behind them and the body settled
    # back by a centimetre. Without a translation to follow (hinted False) the feet alone hold it.
    optimizer = PhysicsOptimizer(skeleton, settings=UNTIMED)
    rest = np.broadcast_to(np.eye(3), (24, 3, 3))
    still = np.zeros((24, 3))
    planted = np.array([0.95, 0.95])
    results = [optimizer.step(rest, still, planted, np.zeros(3) if hinted or i == 0 else None) for i in range(60)]
    trans = np.array([r.tran for r in results])
    _, joints = global_joints(np.array([r.pose for r in results]), trans, skeleton)
    feet = joints[:, [10, 11]]
    assert np.abs(feet - feet[0]).max() < 1e-3                 # planted feet neither slide nor sink
    assert np.abs(trans).max() < 0.002
    assert np.linalg.norm(trans[-1] - trans[-2]) * 60 < 0.02   # at rest by the end
    assert all(set(r.contacts) == {10, 11} for r in results[1:])
    angles = [np.degrees(np.arccos(np.clip((np.trace(r.pose, axis1=1, axis2=2) - 1) / 2, -1, 1))).max()
              for r in results]
    assert max(angles) < 1.0


def test_without_support_the_body_falls_at_g(skeleton):
    # no velocity tracking and no contact: only the (penalised) virtual root force could hold the
    # body up, so it falls freely; semi-implicit Euler gives y_n = y_0 - g dt^2 n (n + 1) / 2
    settings = PhysicsSettings(velocity_weight=0.0, root_velocity_weight=0.0, max_iter=4000, eps_abs=1e-6, eps_rel=1e-6)
    optimizer = PhysicsOptimizer(skeleton, fps=60, settings=settings)
    rest = np.broadcast_to(np.eye(3), (24, 3, 3))
    start = np.array([0.0, 1.0, 0.0])
    optimizer.step(rest, np.zeros((24, 3)), np.zeros(2), start)
    n = 10
    for _ in range(n):
        result = optimizer.step(rest, np.zeros((24, 3)), np.zeros(2))
    dt = 1 / 60
    assert result.tran[1] == pytest.approx(1.0 - 9.81 * dt ** 2 * n * (n + 1) / 2, abs=1e-4)
    assert result.contacts == ()


def test_first_frame_is_the_input_lifted_out_of_the_floor(skeleton):
    optimizer = PhysicsOptimizer(skeleton, settings=UNTIMED)
    rest = np.broadcast_to(np.eye(3), (24, 3, 3))
    result = optimizer.step(rest, np.zeros((24, 3)), np.array([0.9, 0.9]), np.array([0.5, -0.03, 2.0]))
    assert result.status == "initialised" and not result.fell_back
    assert result.tran == pytest.approx([0.5, 0.0, 2.0], abs=1e-6)  # the rest feet touch the floor at root height 0
    np.testing.assert_array_equal(result.pose, rest)
    optimizer.step(rest, np.zeros((24, 3)), np.array([0.9, 0.9]))
    optimizer.reset()
    assert optimizer.frames == 0 and optimizer.fallbacks == 0
    again = optimizer.step(rest, np.zeros((24, 3)), np.array([0.9, 0.9]), np.array([1.0, 0.2, 0.0]))
    assert again.tran == pytest.approx([1.0, 0.2, 0.0])


def test_a_frame_past_its_deadline_falls_back_to_the_kinematic_pose(skeleton, walk):
    estimate = walk[1]
    optimizer = PhysicsOptimizer(skeleton, settings=PhysicsSettings(deadline_s=1e-9))
    for i in range(6):
        result = optimizer.step(estimate.pose[i], estimate.joint_velocity[i], estimate.contact_prob[i],
                                estimate.tran[i])
    assert optimizer.fallbacks == 5 and optimizer.frames == 6
    assert result.fell_back and result.deadline_missed and result.status == "deadline missed"
    np.testing.assert_allclose(result.pose, estimate.pose[5])
    with pytest.raises(ValueError, match="deadline_s"):
        PhysicsOptimizer(skeleton, settings=PhysicsSettings(deadline_s=0.0))


def test_default_settings_stop_on_iterations_not_the_clock(skeleton, walk):
    # OSQP 1.x refuses time_limit 0, so "no clock" is its 1e10 s default; adaptive_rho 1 adapts every
    # adaptive_rho_interval iterations (2 would adapt on a fraction of the setup time); no polishing
    estimate = walk[1]
    optimizer = PhysicsOptimizer(skeleton)
    assert optimizer.settings.deadline_s is None
    for i in range(3):
        optimizer.step(estimate.pose[i], estimate.joint_velocity[i], estimate.contact_prob[i], estimate.tran[i])
    osqp_settings = optimizer.solver.settings
    assert osqp_settings.time_limit >= 1e9  # over 30 years per frame
    assert osqp_settings.adaptive_rho == 1 and osqp_settings.adaptive_rho_interval > 0
    assert osqp_settings.polishing == 0
    assert osqp_settings.max_iter == optimizer.settings.max_iter


def test_same_input_same_physics_under_cpu_load(skeleton, walk):
    # the default settings on a loaded CPU: busy processes beside it change no bit of the result
    import subprocess
    import sys
    estimate = walk[1]

    def run():
        optimizer = PhysicsOptimizer(skeleton)
        results = [optimizer.step(estimate.pose[i], estimate.joint_velocity[i], estimate.contact_prob[i],
                                  estimate.tran[i]) for i in range(len(estimate.pose))]
        return np.array([r.pose for r in results]), np.array([r.tran for r in results]), optimizer.fallbacks

    quiet = run()
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(3)]
    try:
        loaded = run()
    finally:
        for proc in busy:
            proc.kill()
            proc.wait()
    assert quiet[2] == loaded[2] == 0
    np.testing.assert_array_equal(quiet[0], loaded[0])
    np.testing.assert_array_equal(quiet[1], loaded[1])


def test_a_degenerate_skeleton_is_refused_and_a_degenerate_frame_falls_back(skeleton, walk):
    from reference_runtime.body.skeleton import Skeleton
    flat = Skeleton(skeleton.parents, np.zeros_like(skeleton.rest_joints), "all zero")
    with pytest.raises(InputError, match="skeleton.: degenerate"):
        PhysicsOptimizer(flat)
    one_short_bone = skeleton.rest_joints.copy()
    one_short_bone[20] = one_short_bone[18]  # left wrist on the left elbow: the forearm has no length
    with pytest.raises(InputError, match=r"segments \[18\]"):
        PhysicsOptimizer(Skeleton(skeleton.parents, one_short_bone, "short forearm"))
    # finite but absurd velocities (1e20 m/s, a broken network) make OSQP refuse its data (an
    # OSQPException before): each such frame is a fallback, never an exception
    from reference_runtime.physics.dynamics import exp_so3
    rng = np.random.default_rng(0)
    optimizer = PhysicsOptimizer(skeleton)
    with np.errstate(over="ignore", invalid="ignore"):
        results = [optimizer.step(exp_so3(rng.normal(0, 1.5, (24, 3))), rng.normal(0, 1e20, (24, 3)),
                                  rng.uniform(0, 1, 2), rng.normal(0, 1e20, 3)) for _ in range(10)]
    assert all(r.fell_back for r in results[1:])
    assert optimizer.statuses.get("degenerate problem", 0) > 0


def test_bad_inputs_name_the_field(skeleton):
    optimizer = PhysicsOptimizer(skeleton)
    rest = np.broadcast_to(np.eye(3), (24, 3, 3))
    with pytest.raises(InputError, match="pose_local"):
        optimizer.step(rest[:23], np.zeros((24, 3)), np.zeros(2))
    bad_velocity = np.zeros((24, 3))
    bad_velocity[3, 1] = np.nan
    with pytest.raises(InputError, match="joint_velocity"):
        optimizer.step(rest, bad_velocity, np.zeros(2))
    with pytest.raises(InputError, match="contact_prob"):
        optimizer.step(rest, np.zeros((24, 3)), np.array([3.0, -2.0]))  # logits, not probabilities
    with pytest.raises(ValueError):
        PhysicsOptimizer(skeleton, velocity_frame="body")


def test_benchmark_reports_its_numbers(skeleton):
    report = run_benchmark(seconds=1.5, compare_release_velocity=False)
    assert report["sequence"]["frames"] == 90
    qp = report["qp"]
    assert qp["frames"] == 90 and len(qp["wall_ms"]) == 4
    assert qp["wall_ms"]["p50"] > 0 and qp["cpu_ms"]["p99"] >= qp["cpu_ms"]["p50"]
    stage = report["stage"]  # the whole step per frame, at least its QP
    assert stage["cpu_ms"]["p50"] >= qp["cpu_ms"]["p50"] and stage["wall_ms"]["p99"] >= stage["wall_ms"]["p50"] > 0
    assert stage["target_p99_ms"] == 1.5 and qp["whole_solves"] == 0
    assert set(report["with_physics"]) == set(report["without_physics"])


def test_pip_contact_candidates_and_leaf_choice(skeleton):
    from reference_runtime.physics.optimizer import PIP_CONTACT_JOINTS
    settings = PhysicsSettings(force_joints=PIP_CONTACT_JOINTS, max_iter=4000)
    optimizer = PhysicsOptimizer(skeleton, settings=settings)
    assert optimizer.problem_size["variables"] == 63 + 16 * 16
    rest = np.broadcast_to(np.eye(3), (24, 3, 3))
    # kneeling: thighs down, shanks and feet back along the floor, the knees on it
    from reference_runtime.physics.dynamics import exp_so3
    kneeling = rest.copy()
    kneeling[4] = kneeling[5] = kneeling[7] = kneeling[8] = exp_so3(np.array([np.pi / 2, 0.0, 0.0]))
    drop = skeleton.rest_joints[4, 1] - skeleton.floor_y
    results = [optimizer.step(kneeling, np.zeros((24, 3)), np.array([0.0, 0.0]), np.array([0.0, -drop, 0.0]))
               for _ in range(5)]
    assert {4, 5} <= set(results[-1].contacts)
    _, joints = global_joints(results[-1].pose[None], results[-1].tran[None], skeleton)
    assert joints[0, [4, 5], 1].min() > skeleton.floor_y - 1e-3  # held by contact forces, not sinking
    with pytest.raises(ValueError, match="kinematic_leaves"):
        PhysicsOptimizer(skeleton, settings=PhysicsSettings(kinematic_leaves=(4,)))


def test_a_30_fps_stream_takes_one_stable_step_per_frame(skeleton):
    # stable PD laws: one 1/30 s step per frame (PIP's explicit laws needed two of 1/60 s)
    truth = walking_sequence(skeleton, seconds=2.0, fps=30.0)
    estimate = noisy_estimate(truth, skeleton, seed=1)
    pose, tran, optimizer, _ = run_physics(estimate, skeleton, UNTIMED)
    assert optimizer.substeps == 1 and optimizer.dt == pytest.approx(1 / 30)
    assert len(optimizer.iterations) == len(truth.pose) - 1
    assert PhysicsOptimizer(skeleton, fps=30, settings=PhysicsSettings(max_step_hz=60)).substeps == 2
    before = evaluate(estimate.pose, estimate.tran, truth, skeleton)
    after = evaluate(pose, tran, truth, skeleton)
    assert optimizer.fallbacks == 0
    assert after["jitter_m_s3"] < 0.75 * before["jitter_m_s3"]
    assert after["floor_penetration_cm"] < 0.2 * before["floor_penetration_cm"]
    # the body keeps up with the walk in real time (the release's 1/60 s steps at 30 fps would halve it)
    assert (tran[-1, 2] - tran[0, 2]) == pytest.approx(truth.tran[-1, 2] - truth.tran[0, 2], rel=0.15)


def test_nonsense_input_falls_back_and_physics_recovers(skeleton):
    from reference_runtime.physics.dynamics import exp_so3
    rng = np.random.default_rng(0)
    optimizer = PhysicsOptimizer(skeleton, settings=UNTIMED)
    for _ in range(15):  # a new random body every frame: no physical motion can follow it
        result = optimizer.step(exp_so3(rng.normal(0, 1.5, (24, 3))), rng.normal(0, 3, (24, 3)),
                                rng.uniform(0, 1, 2), rng.normal(0, 1, 3))
        assert np.all(np.isfinite(result.pose)) and np.all(np.isfinite(result.tran))
    assert optimizer.fallbacks >= 10
    assert np.abs(result.tran).max() < 5.0
    rest = np.broadcast_to(np.eye(3), (24, 3, 3))
    results = [optimizer.step(rest, np.zeros((24, 3)), np.array([0.95, 0.95])) for _ in range(40)]
    assert not any(r.fell_back for r in results[5:])


def test_reduced_qp_gives_the_whole_qps_physics_and_costs_less(skeleton, walk):
    # arms and head minimised in closed form (Schur complement): the same physics as the whole QP to
    # OSQP's tolerance, in clearly less OSQP time. Both run interleaved in this process, so the
    # machine's load falls on both alike
    estimate = walk[1]
    whole_settings = PhysicsSettings(reduced_joints=())
    poses, qp_cpu = {}, {"reduced": [], "whole": []}
    for _ in range(2):
        for name, settings in (("reduced", PhysicsSettings()), ("whole", whole_settings)):
            pose, tran, optimizer, _ = run_physics(estimate, skeleton, settings)
            assert optimizer.fallbacks == 0
            poses[name] = pose, tran
            qp_cpu[name] += optimizer.solve_cpu_times_ms
    reduced = PhysicsOptimizer(skeleton).problem_size
    assert reduced["variables"] == 95 and reduced["osqp_variables"] == 65
    assert PhysicsOptimizer(skeleton, settings=whole_settings).problem_size["osqp_variables"] == 95
    np.testing.assert_allclose(poses["reduced"][0], poses["whole"][0], atol=2e-3)
    np.testing.assert_allclose(poses["reduced"][1], poses["whole"][1], atol=2e-3)
    assert np.median(qp_cpu["reduced"]) < 0.8 * np.median(qp_cpu["whole"])
    with pytest.raises(ValueError, match="reduced_joints"):
        PhysicsOptimizer(skeleton, settings=PhysicsSettings(reduced_joints=(10,)))


def test_a_hand_at_the_floor_is_held_by_the_whole_qp(skeleton):
    # lying face down on straight arms (a push-up): the hands lowest. The input sinks the body 5 cm a
    # frame into the floor; the hands' no-sinking rows are not in the reduced QP, so those frames are
    # solved whole, and the hands stay on the floor
    from reference_runtime.physics.dynamics import exp_so3
    pose = np.broadcast_to(np.eye(3), (24, 3, 3)).copy()
    pose[0] = exp_so3(np.array([np.pi / 2, 0.0, 0.0]))
    pose[16], pose[17] = exp_so3(np.array([0.0, -np.pi / 2, 0.0])), exp_so3(np.array([0.0, np.pi / 2, 0.0]))
    optimizer = PhysicsOptimizer(skeleton, settings=UNTIMED)
    tran = optimizer.step(pose, np.zeros((24, 3)), np.zeros(2), np.array([0.0, -0.5, 0.0])).tran.copy()
    _, joints = global_joints(pose[None], tran[None], skeleton)
    assert joints[0, [22, 23], 1] == pytest.approx(skeleton.floor_y, abs=1e-6)  # lifted onto its hands
    for _ in range(10):
        tran[1] -= 0.05
        result = optimizer.step(pose, np.zeros((24, 3)), np.zeros(2), tran)
        _, joints = global_joints(result.pose[None], result.tran[None], skeleton)
        assert joints[0, [22, 23], 1].min() > skeleton.floor_y - 5e-3
    assert optimizer.fallbacks == 0 and optimizer.whole_solves > 0
