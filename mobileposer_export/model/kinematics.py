"""Torch pieces shared by the eager reference and the exported step graphs (export-friendly ops only)."""

from __future__ import annotations

import torch

from reference_runtime.constants import (
    CONTACT_PROB_RANGE, GRAVITY_VELOCITY, IGNORED_JOINTS, LEFT_FOOT, N_JOINTS, REDUCED_JOINTS, RIGHT_FOOT,
    SMPL_PARENTS,
)

_REDUCED_POS = {j: i for i, j in enumerate(REDUCED_JOINTS)}
# Joints whose local rotation comes from the network: neither ignored nor the root.
_PREDICTED = [j for j in range(N_JOINTS) if j not in IGNORED_JOINTS]
_PREDICTED_IDX = [_REDUCED_POS[j] for j in _PREDICTED]
_PREDICTED_PARENT_IDX = [_REDUCED_POS[SMPL_PARENTS[j]] for j in _PREDICTED]
# Where each of the 24 output joints is found in [root, predicted locals..., identity].
_ASSEMBLY = [0 if j == 0 else (1 + _PREDICTED.index(j) if j in _PREDICTED else 1 + len(_PREDICTED))
             for j in range(N_JOINTS)]


def r6d_to_matrix(r6d: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3), the release's decoding (columns; NaN from zero norms become 0)."""
    a, b = r6d[..., 0:3], r6d[..., 3:6]
    c0 = a / torch.linalg.vector_norm(a, dim=-1, keepdim=True)
    c1 = b - (c0 * b).sum(dim=-1, keepdim=True) * c0
    c1 = c1 / torch.linalg.vector_norm(c1, dim=-1, keepdim=True)
    c2 = torch.linalg.cross(c0, c1, dim=-1)
    r = torch.stack((c0, c1, c2), dim=-1)
    return torch.where(torch.isnan(r), torch.zeros_like(r), r)


def reduced_r6d_to_local_pose(r6d: torch.Tensor) -> torch.Tensor:
    """(N, 96) global r6d of the 16 reduced joints -> (N, 24, 3, 3) local rotations, root global."""
    n = r6d.shape[0]
    glob = r6d_to_matrix(r6d.reshape(n, len(REDUCED_JOINTS), 6))
    child = glob[:, _PREDICTED_IDX]
    parent = glob[:, _PREDICTED_PARENT_IDX]
    local = parent.transpose(-1, -2) @ child
    eye = torch.eye(3, dtype=r6d.dtype).expand(n, 1, 3, 3)
    parts = torch.cat((glob[:, 0:1], local, eye), dim=1)
    return parts[:, _ASSEMBLY]


def contact_score(logits: torch.Tensor, use_probability: bool) -> torch.Tensor:
    """The larger contact score: raw logit (released online code) or its sigmoid (paper, offline)."""
    best = logits.max(dim=-1).values
    return torch.sigmoid(best) if use_probability else best


def fusion_weight(score: torch.Tensor) -> torch.Tensor:
    lo, hi = CONTACT_PROB_RANGE
    return (score.clamp(lo, hi) - lo) / (hi - lo)


GRAVITY = torch.tensor(GRAVITY_VELOCITY)  # built once, not per frame


def online_translation_step(joints: torch.Tensor, logits: torch.Tensor, net_root_velocity: torch.Tensor,
                            last_feet: torch.Tensor, root_y: torch.Tensor, tran: torch.Tensor,
                            floor_y: float, use_probability: bool):
    """One frame of translation fusion and the floor rule.

    joints (24, 3) at the output frame; logits (2,); net_root_velocity (3,) metres/frame;
    last_feet (2, 3); root_y (1,); tran (3,). Returns velocity, new tran, new root_y, new feet.
    """
    feet = joints[[LEFT_FOOT, RIGHT_FOOT]]
    foot_delta = last_feet - feet
    left_supports = logits[0] > logits[1]
    contact_velocity = torch.where(left_supports, foot_delta[0], foot_delta[1]) + GRAVITY.to(joints.dtype)
    weight = fusion_weight(contact_score(logits, use_probability))
    velocity = net_root_velocity * (1 - weight) + contact_velocity * weight
    foot_y = root_y + feet[:, 1].min().reshape(1)
    vy = velocity[1:2]
    vy = torch.where(foot_y + vy <= floor_y, floor_y - foot_y, vy)
    velocity = torch.cat((velocity[0:1], vy, velocity[2:3]))
    return velocity, tran + velocity, root_y + vy, feet
