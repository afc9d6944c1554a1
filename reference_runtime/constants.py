"""Facts of the MobilePoser model shared by the torch side and the runtime (one copy)."""

from __future__ import annotations

import numpy as np

N_JOINTS = 24
SMPL_PARENTS: tuple[int, ...] = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)
JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "l_hip", "r_hip", "spine1", "l_knee", "r_knee", "spine2", "l_ankle", "r_ankle", "spine3",
    "l_foot", "r_foot", "neck", "l_collar", "r_collar", "head", "l_shoulder", "r_shoulder", "l_elbow",
    "r_elbow", "l_wrist", "r_wrist", "l_hand", "r_hand",
)
REDUCED_JOINTS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19)
IGNORED_JOINTS: tuple[int, ...] = (0, 7, 8, 10, 11, 20, 21, 22, 23)
LEFT_FOOT, RIGHT_FOOT = 10, 11

# Sensor sites, in the order of the 60-float input vector.
SITES: tuple[str, ...] = ("left_wrist", "right_wrist", "left_thigh", "right_thigh", "head")
N_SITES = len(SITES)
SITE_JOINTS: tuple[int, ...] = (18, 19, 1, 2, 15)  # bones whose orientation each site reports
PELVIS_JOINT = 0
IMU_DIM = 12 * N_SITES  # 15 acc values, then 45 orientation values

COMBOS: dict[str, tuple[int, ...]] = {
    "lw_rp_h": (0, 3, 4), "rw_rp_h": (1, 3, 4), "lw_lp_h": (0, 2, 4), "rw_lp_h": (1, 2, 4),
    "lw_lp": (0, 2), "lw_rp": (0, 3), "rw_lp": (1, 2), "rw_rp": (1, 3),
    "lp_h": (2, 4), "rp_h": (3, 4), "lp": (2,), "rp": (3,),
}

FPS = 30
ACC_SCALE = 30.0
VEL_SCALE = 2.0
VEL_TO_METRES_PER_FRAME = FPS / VEL_SCALE  # velocity net output is metres/frame times this
PAST_FRAMES = 40
FUTURE_FRAMES = 5
WINDOW = PAST_FRAMES + FUTURE_FRAMES
OUTPUT_INDEX = PAST_FRAMES  # results are read at this window index
# The newest frame sits at index WINDOW - 1 = 44, so the call fed frame i describes frame i - 4.
OUTPUT_LAG_FRAMES = WINDOW - 1 - OUTPUT_INDEX
GRAVITY_VELOCITY = np.array([0.0, -0.018, 0.0], dtype=np.float32)
CONTACT_PROB_RANGE = (0.5, 0.9)  # fusion weight ramps from 0 to 1 over this range
CONTACT_LABEL_THRESHOLD_M = 0.008

MODES = ("stream", "compat", "offline")
# incremental: the bidirectional nets carry their forward state and look L frames ahead (issue 15)
INCREMENTAL = "incremental"
WINDOW_MODES = ("stream", "compat")
ONLINE_MODES = WINDOW_MODES + (INCREMENTAL,)  # the modes with step graphs, one call per frame
REFERENCE_MODES = MODES + (INCREMENTAL,)
LOOKAHEADS = (0, 1, 2, 3, 4)
DEFAULT_LOOKAHEAD = OUTPUT_LAG_FRAMES  # the release's latency


def site_mask(sites) -> np.ndarray:
    """Boolean mask over the 60 input floats that keeps the given site indices."""
    mask = np.zeros((N_SITES, 12), dtype=bool)
    mask[list(sites)] = True
    acc = mask[:, :3].reshape(-1)
    ori = np.repeat(mask[:, 0], 9)
    return np.concatenate([acc, ori])

# the file naming an export directory's artifacts with their sha256 (artifacts.manifest reads it)
MANIFEST_NAME = "manifest.json"

# Every verdict checks that both sides' poses are rotations to this (largest |R^T R - I| entry or
# |det R - 1|): every artifact's are to 1e-5, and angles between non-rotations shrink (a matrix scaled
# 3x made a failing int8 graph pass).
POSE_ROTATION_TOLERANCE = 1e-4
