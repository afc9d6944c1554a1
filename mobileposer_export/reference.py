"""Eager torch float reference of the MobilePoser pipeline, in three modes.

- compat: the release's forward_online (window by repetition, read at index 40, velocity LSTM
  over the whole window from the carried state, raw-logit contact choice and fusion weight).
- offline: the release's forward_offline (all networks over the whole sequence at once).
- stream: our design; bidirectional nets as in compat, but the velocity LSTM advances one step per
  frame on the output frame's input and the fusion uses the contact probability (sigmoid).

This module is deliberately the plain, unpruned computation: exported step graphs are checked
against it.
"""

from __future__ import annotations

import numpy as np
import torch

from reference_runtime.constants import (
    IMU_DIM, LEFT_FOOT, MODES, N_JOINTS, OUTPUT_INDEX, RIGHT_FOOT,
    VEL_TO_METRES_PER_FRAME, WINDOW,
)
from reference_runtime.results import FrameResult, online_frame_index, stack_results
from reference_runtime.skeleton import Skeleton

from .kinematics import GRAVITY, contact_score, fusion_weight, online_translation_step, reduced_r6d_to_local_pose
from .models import MobilePoserNetworks


class TorchReference:
    """Backend with the common interface: reset(), step(frame) -> FrameResult, run(imu) -> dict."""

    backend = "torch"
    precision = "fp32"

    def __init__(self, model: MobilePoserNetworks, skeleton: Skeleton, mode: str = "stream"):
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; expected one of {', '.join(MODES)}")
        self.model = model.eval()
        self.skeleton = skeleton
        self.mode = mode
        self.floor_y = skeleton.floor_y
        self.reset()

    def reset(self) -> None:
        """Clear the window, the velocity LSTM state, the feet, the root height and the translation."""
        self.window: torch.Tensor | None = None
        self.velocity_state = None
        self.last_feet = torch.from_numpy(self.skeleton.rest_feet).float()
        self.root_y = torch.zeros(1)
        self.tran = torch.zeros(3)
        self.calls = 0

    def _networks(self, window: torch.Tensor):
        """Bidirectional nets over a (T, 60) window; returns joints (T,72), r6d (T,96), logits (T,2), features."""
        x = window.unsqueeze(1)
        joints, _ = self.model.joints_net(x)
        features = torch.cat((joints, x), dim=-1)
        r6d, _ = self.model.pose_net(features)
        logits, _ = self.model.contact_net(features)
        return joints[:, 0], r6d[:, 0], logits[:, 0], features

    @torch.no_grad()
    def step(self, frame) -> FrameResult:
        if self.mode == "offline":
            raise RuntimeError("offline mode has no per-frame step; use run() over the whole sequence")
        x = torch.as_tensor(np.asarray(frame, dtype=np.float32)).reshape(1, IMU_DIM)
        window = x.repeat(WINDOW, 1) if self.window is None else torch.cat((self.window[1:], x))
        joints, r6d, logits, features = self._networks(window)
        if self.mode == "compat":
            velocity_out, self.velocity_state = self.model.velocity_net(features, self.velocity_state)
            velocity_out = velocity_out[OUTPUT_INDEX, 0]
        else:
            velocity_out, self.velocity_state = self.model.velocity_net(
                features[OUTPUT_INDEX:OUTPUT_INDEX + 1], self.velocity_state)
            velocity_out = velocity_out[0, 0]
        joints40 = joints[OUTPUT_INDEX].reshape(N_JOINTS, 3)
        logits40 = logits[OUTPUT_INDEX]
        net_root_velocity = velocity_out[0:3] / VEL_TO_METRES_PER_FRAME
        _, self.tran, self.root_y, self.last_feet = online_translation_step(
            joints40, logits40, net_root_velocity, self.last_feet, self.root_y, self.tran,
            self.floor_y, use_probability=self.mode == "stream")
        self.window = window
        pose = reduced_r6d_to_local_pose(r6d[OUTPUT_INDEX:OUTPUT_INDEX + 1])[0]
        result = FrameResult(
            pose=pose.numpy().copy(), joints=joints40.numpy().copy(), tran=self.tran.numpy().copy(),
            contact_logits=logits40.numpy().copy(),
            joint_velocity=velocity_out.reshape(N_JOINTS, 3).numpy().copy(),
            frame_index=online_frame_index(self.calls))
        self.calls += 1
        return result

    @torch.no_grad()
    def run(self, imu) -> dict[str, np.ndarray]:
        """Outputs for a whole (T, 60) sequence; online modes call step() once per frame from a reset."""
        imu = np.asarray(imu, dtype=np.float32)
        self.reset()
        if self.mode != "offline":
            return stack_results([self.step(frame) for frame in imu])
        return self._run_offline(torch.from_numpy(imu))

    def _run_offline(self, imu: torch.Tensor) -> dict[str, np.ndarray]:
        joints, r6d, logits, features = self._networks(imu)
        velocity_out, self.velocity_state = self.model.velocity_net(features, self.velocity_state)
        velocity_out = velocity_out[:, 0]
        joints = joints.reshape(-1, N_JOINTS, 3)
        n = joints.shape[0]
        zero = torch.zeros(1, 3)
        left_delta = torch.cat((zero, joints[:-1, LEFT_FOOT] - joints[1:, LEFT_FOOT]))
        right_delta = torch.cat((zero, joints[:-1, RIGHT_FOOT] - joints[1:, RIGHT_FOOT]))
        right_supports = (logits.argmax(dim=1) == 1).unsqueeze(1)
        contact_velocity = torch.where(right_supports, right_delta, left_delta) + GRAVITY
        weight = fusion_weight(contact_score(logits, use_probability=True)).unsqueeze(1)
        net_root_velocity = velocity_out[:, 0:3] / VEL_TO_METRES_PER_FRAME
        velocity = net_root_velocity * (1 - weight) + contact_velocity * weight
        lowest_foot = joints[:, [LEFT_FOOT, RIGHT_FOOT], 1].min(dim=1).values
        root_y = 0.0
        for i in range(n):  # the floor rule is sequential: each frame depends on the running height
            foot_y = root_y + float(lowest_foot[i])
            if foot_y + float(velocity[i, 1]) <= self.floor_y:
                velocity[i, 1] = self.floor_y - foot_y
            root_y += float(velocity[i, 1])
        tran = torch.cumsum(velocity, dim=0)
        return {
            "pose": reduced_r6d_to_local_pose(r6d).numpy(),
            "joints": joints.numpy(),
            "tran": tran.numpy(),
            "contact_logits": logits.numpy(),
            "frame_index": np.arange(n, dtype=np.int64),
        }
