"""Physics that helps: on every golden sequence (the demo checkpoint's stream output against the
sequence's ground truth) physics keeps MPJPE and the 1 s translation error and improves jitter,
floor penetration and foot skating."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from reference_runtime.backends.results import stack_results
from reference_runtime.body.rotations import axis_angle_to_matrix, forward_kinematics
from reference_runtime.comparator import metrics
from reference_runtime.constants import FPS
from reference_runtime.io.files import load_npz
from reference_runtime.stream import StreamRunner, load_physics, refine_result

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR, resolve_skeleton_for
from mobileposer_export.model.checkpoints import load_checkpoint
from mobileposer_export.model.torch_backend import TorchReference
from mobileposer_export.validation.golden import sequence_names

# no worse: within this much of the kinematic figure (cm)
MPJPE_TOLERANCE_CM = 0.1
TRANSLATION_TOLERANCE_CM = 0.1
# better, except where the kinematic figure is already below what anyone could see; there the
# physics may not add more than this (jitter of 1 m/s^3 is a third difference of 0.04 mm at 30 fps)
JITTER_FLOOR_M_S3 = 1.0
PENETRATION_FLOOR_CM = 0.05
SKATING_FLOOR_CM = 0.05
# translation error still worse on these: the network's legs push the feet up to 7 cm into the
# floor (lunge, squat), and the root the physics lifts out of it follows the ground truth less
# well vertically than the network's own translation (vertical 1 s error 2.2 -> 4.6 cm on the
# lunge, 4.3 -> 7.3 on the squat; horizontal within 0.15 cm). Tracking the root's height harder
# (weight 2-4) with softer leg-angle PD (0.1-0.3), so the legs bend out of the floor instead,
# brings the vertical back (lunge 2.1, squat 4.6) but moves the squat's horizontal error up (x 5.6
# -> 5.8, z 12.6 -> 12.9). Measured again (issue 16 item 4; figures as 1 s translation off -> on,
# cm): the physics root is where the network's pose puts its lowest point on the floor (its root
# height above that point equals the network pose's to 0.5 cm), and the network's legs are straighter
# than the truth's on the way down (squat frame 40: 89.8 cm above the lowest point, truth 71.5), so
# the network's translation is the better height. Vertical weight 4 with leg-angle weight 0.1 on
# hips, knees and ankles fixes the lunge (13.07 -> 12.96) but not the squat (14.92 -> 15.49: its
# horizontal error rises, z 12.64 -> 12.88), and on the other sequences it costs MPJPE (box_lw_lp
# 2.99 -> 4.17, sit_stand_lp_h 4.69 -> 5.70, run_rp_h 5.67 -> 6.10: soft legs lag); softening the
# legs only while the floor holds the root above its target (a per-frame weight switch) oscillates
# (mixed_rw_rp jitter 15.7 -> 79). Bending a sunk leg's reference pose out of the floor (knee flexed
# until hip-to-ankle fits an ankle raised by d^2 / (d + 2 cm), d its depth; thigh aimed at it; foot
# orientation kept) before lifting the root by what is left fixes the squat (14.92 -> 14.89) and
# brings the lunge to 13.52 (off 13.07; what is left is vertical, frames 80-94 and 100-118, where the
# network's translation rises 2-5 cm above where held feet and gravity leave the root), but raises
# mixed_rw_rp's jitter (17.2 -> 17.8) and the stage's CPU time by 11 % (mean 1.23 -> 1.37 ms):
# not adopted. Strict: the mark fails once a sequence passes.
TRANSLATION_STILL_WORSE = {"lunge_lw_rp", "squat_rp"}
# jitter and skating still worse on mixed_rw_rp (15.7 -> 17.2 m/s^3, 0.84 -> 0.86 cm/frame): a foot
# held while the network's contact probability is high jumps back to the network's pose in one
# frame when the probability drops (the pose PD is nearly deadbeat, for MPJPE). Most of the excess
# jerk is in a few windows: frames 110-114 (both feet held, the left's probability falling 0.78 ->
# 0.5, so its slide bound opens), 41-45 (the right foot released, 0.98 -> 0.10) and 33-35.
# Measured again (issue 16 item 4): much of the excess is the root ringing for 2-3 frames after the
# network's own translation jumps (its jerk 211 and 185 m/s^3 at jerk windows 27-28, 288 and 350 at
# 104-105; the root's target velocity is the translation's change per frame, so the jump is a
# one-frame velocity spike). Blending the root's target velocity (0.5-0.7 of the network's root
# velocity output, the rest the translation's change) fixes this sequence (jitter 14.9-15.2,
# skating 0.837-0.841) but moves sit_stand_lp_h's 1 s translation +0.19 to +0.26 cm (tolerance
# 0.1); at 0.3, sit_stand is +0.10 and skating here 0.847. None of the drift settings tried
# (fraction 0.8-1.0, 0.1-0.3 s) satisfies both: the correction moves held feet too (a larger or
# faster one raises the skating here). Bounding a held foot's slide by the network foot's
# horizontal speed (not its 3-D speed, which its sinking into the floor inflates) brings skating
# here to 0.837 and lowers it on every other sequence but wave_rw_rp_h (equal), but raises jitter
# (here 18.6, on run_rp_h 204.9 -> 216.0).
SMOOTHING_STILL_WORSE = {"mixed_rw_rp"}


@pytest.fixture(scope="module")
def figures():
    """figures(name) -> (physics off, physics on, optimizer), each sequence computed once."""
    checkpoint = load_checkpoint(DEMO_CHECKPOINT)
    demo = checkpoint, resolve_skeleton_for(checkpoint)
    done = {}

    def get(name):
        if name not in done:
            done[name] = _off_and_on(name, demo)
        return done[name]
    return get


def _figures(out: dict, sequence: dict, skeleton, keep: slice) -> dict:
    frames = out["frame_index"][keep]
    rest = np.asarray(skeleton.rest_joints, dtype=np.float64)
    tran = out["tran"][keep].astype(np.float64)
    _, joints = forward_kinematics(out["pose"][keep].astype(np.float64), rest, skeleton.parents, root_position=tran)
    true_tran = np.asarray(sequence["gt_tran"], dtype=np.float64)[frames]
    true_pose = axis_angle_to_matrix(np.asarray(sequence["gt_pose_aa"], dtype=np.float64)[frames])
    _, true_joints = forward_kinematics(true_pose, rest, skeleton.parents, root_position=true_tran)
    return {
        "mpjpe": metrics.mpjpe(joints, true_joints),
        "translation": metrics.root_translation_error(tran, true_tran, FPS),
        "jitter": metrics.jitter(joints, FPS),
        "penetration": metrics.floor_penetration(joints, skeleton.floor_y),
        "skating": metrics.foot_skating(joints, np.asarray(sequence["gt_contact"])[frames] > 0),
    }


def _off_and_on(name: str, demo):
    checkpoint, skeleton = demo
    sequence = load_npz(GOLDEN_DIR / "sequences" / f"{name}.npz")
    reference = TorchReference(checkpoint.build_model(), skeleton, "stream")
    runner = StreamRunner(reference)  # the kinematic results once; physics refines copies of them
    runner.reset()
    kinematic = [runner.step(frame) for frame in np.asarray(sequence["imu"], dtype=np.float32)]
    optimizer = load_physics(reference.card.skeleton, reference.card.floor_y)
    refined = [refine_result(copy.deepcopy(result), optimizer) for result in kinematic]
    keep = slice(reference.lookahead, None)  # the warm-up outputs all describe frame 0
    off = _figures(stack_results(kinematic), sequence, skeleton, keep)
    on = _figures(stack_results(refined), sequence, skeleton, keep)
    return off, on, optimizer


def _improved(off: float, on: float, floor: float) -> bool:
    return on < off or (off < floor and on < floor)


def _table(off: dict, on: dict) -> str:
    return ", ".join(f"{k} {off[k]:.3f} -> {on[k]:.3f}" for k in off)


def _sequences(still_failing: set[str], reason: str):
    """Every golden sequence; those known to fail still marked strict xfail (the mark fails once they pass)."""
    return [pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=reason)) if n in still_failing else n
            for n in sequence_names()]


@pytest.mark.parametrize("name", sequence_names())
def test_physics_keeps_mpjpe_and_removes_floor_penetration(name, figures):
    off, on, optimizer = figures(name)
    assert optimizer.fallbacks == 0, _table(off, on)
    assert on["mpjpe"] <= off["mpjpe"] + MPJPE_TOLERANCE_CM, _table(off, on)
    assert _improved(off["penetration"], on["penetration"], PENETRATION_FLOOR_CM), _table(off, on)


@pytest.mark.parametrize("name", _sequences(SMOOTHING_STILL_WORSE,
                                             "a released foot jumps back (see SMOOTHING_STILL_WORSE)"))
def test_physics_improves_jitter_and_foot_skating(name, figures):
    off, on, _ = figures(name)
    assert _improved(off["jitter"], on["jitter"], JITTER_FLOOR_M_S3), _table(off, on)
    assert _improved(off["skating"], on["skating"], SKATING_FLOOR_CM), _table(off, on)


@pytest.mark.parametrize("name", _sequences(TRANSLATION_STILL_WORSE,
                                             "translation still worse (see TRANSLATION_STILL_WORSE)"))
def test_physics_keeps_the_translation(name, figures):
    off, on, _ = figures(name)
    assert on["translation"] <= off["translation"] + TRANSLATION_TOLERANCE_CM, \
        f"translation {off['translation']:.3f} -> {on['translation']:.3f} cm"
