"""The incremental mode's step graph (issue 15): one call per IMU frame, every memory an explicit state.

States beyond the window modes' velocity LSTM, feet, root height and translation: the last L + 1 input
frames (`frames`; the call prepends the newest and drops the oldest), and per bidirectional block its
two layers' carried forward LSTM state (`<block>_h`, `<block>_c`, (2, 1, hidden): layer 0, layer 1).
The backward directions start from zero inside the call, so they hold no state.

`mpx export --mode incremental` builds it (export/pipeline.py); export_incremental_onnx writes one fp32
ONNX artifact with its model card (export/card.py: mode, lookahead, states).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from reference_runtime.constants import DEFAULT_LOOKAHEAD, IMU_DIM, INCREMENTAL, LOOKAHEADS, N_JOINTS, VEL_TO_METRES_PER_FRAME
from reference_runtime.io.files import atomic_write
from reference_runtime.body.skeleton import Skeleton
from reference_runtime.artifacts.card import initial_state

from mobileposer_export.model.kinematics import online_translation_step, reduced_r6d_to_local_pose
from mobileposer_export.model.networks import MobilePoserNetworks
from mobileposer_export.model.torch_backend import INCREMENTAL_BLOCKS, IncrementalBlock
from mobileposer_export.export.step_graph import RESULT_OUTPUTS, OnlineStep, StateSpec

_HIDDEN = {"joints": 256, "pose": 256, "contact": 64}


def incremental_state_specs(lookahead: int) -> tuple[StateSpec, ...]:
    """Fixed order: the graph's state inputs and outputs follow it, and so does the model card."""
    lstm = tuple(StateSpec(f"{block}_{part}", f"{block}_{part}_next", (2, 1, _HIDDEN[block]))
                 for block in INCREMENTAL_BLOCKS for part in ("h", "c"))
    return ((StateSpec("frames", "frames_next", (lookahead + 1, IMU_DIM)), StateSpec("started", "started_next", (1,)))
            + lstm + (StateSpec("vel_h", "vel_h_next", (2, 1, 256)), StateSpec("vel_c", "vel_c_next", (2, 1, 256)),
                      StateSpec("last_feet", "last_feet_next", (2, 3)), StateSpec("root_y", "root_y_next", (1,)),
                      StateSpec("tran_prev", "tran", (3,))))


def incremental_names(lookahead: int) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(input names, output names): imu then the states; the results then every next state."""
    specs = incremental_state_specs(lookahead)
    return (("imu",) + tuple(s.name for s in specs),
            RESULT_OUTPUTS + tuple(s.output for s in specs if s.output != "tran"))


def incremental_initial_states(skeleton: Skeleton, lookahead: int) -> dict[str, np.ndarray]:
    return {s.name: initial_state(s.name, s.shape, skeleton) for s in incremental_state_specs(lookahead)}


class IncrementalStepGraph(OnlineStep):
    """(imu, frames, started, <block>_h/_c..., vel_h, vel_c, last_feet, root_y, tran_prev) ->
    (pose, joints, tran, contact_logits, joint_velocity, next states...)."""

    def __init__(self, model: MobilePoserNetworks, skeleton: Skeleton, lookahead: int = DEFAULT_LOOKAHEAD,
                 pruned: bool = True):
        """pruned: the pose and contact blocks compute their output at o only (IncrementalBlock's
        output_o_only); the joints block's outputs at o..i all feed them. pruned=False keeps the
        reference's computation, to measure the saving."""
        super().__init__(skeleton)
        if lookahead not in LOOKAHEADS:
            raise ValueError(f"lookahead {lookahead!r}; expected one of {LOOKAHEADS}")
        model = model.eval()
        self.mode = INCREMENTAL
        self.lookahead = lookahead
        self.pruned = pruned
        self.blocks = nn.ModuleDict({name: IncrementalBlock(net, output_o_only=pruned and name != "joints") for name, net in
                                     zip(INCREMENTAL_BLOCKS, (model.joints_net, model.pose_net, model.contact_net))})
        self.velocity_net = model.velocity_net

    def _block(self, name: str, x: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        out, kept = self.blocks[name](x, [(h[0:1], c[0:1]), (h[1:2], c[1:2])])
        return out, torch.cat([k[0] for k in kept]), torch.cat([k[1] for k in kept])

    def forward(self, imu, frames, started, joints_h, joints_c, pose_h, pose_c, contact_h, contact_c,
                vel_h, vel_c, last_feet, root_y, tran_prev):
        n = self.lookahead + 1
        running = started > 0.5
        window = torch.cat((frames[1:], imu), dim=0)  # frames o..i
        # first call: frames before the first repeat it, and the feet start at rest (all-zero states are a start)
        window = torch.where(running, window, imu.expand(n, IMU_DIM))
        last_feet = torch.where(running, last_feet, self.rest_feet)
        x = window.unsqueeze(1)
        joints_all, joints_h, joints_c = self._block("joints", x, joints_h, joints_c)
        features = torch.cat((joints_all, x), dim=-1)
        r6d, pose_h, pose_c = self._block("pose", features, pose_h, pose_c)
        logits, contact_h, contact_c = self._block("contact", features, contact_h, contact_c)
        velocity_block = self.velocity_net
        vel_hidden = torch.relu(velocity_block.linear1(features[0:1]))
        vel_seq, (vel_h_next, vel_c_next) = velocity_block.rnn(vel_hidden, (vel_h, vel_c))
        joint_velocity = velocity_block.linear2(vel_seq[0]).reshape(N_JOINTS, 3)
        joints = joints_all[0].reshape(N_JOINTS, 3)
        logits = logits[0].reshape(2)
        _, tran, root_y_next, feet = online_translation_step(
            joints, logits, joint_velocity[0] / VEL_TO_METRES_PER_FRAME, last_feet, root_y, tran_prev,
            self.floor_y, use_probability=True)
        pose = reduced_r6d_to_local_pose(r6d[0].reshape(1, -1))[0]
        return (pose, joints, tran, logits, joint_velocity, window, torch.ones_like(started),
                joints_h, joints_c, pose_h, pose_c, contact_h, contact_c, vel_h_next, vel_c_next, feet, root_y_next)


def export_incremental_onnx(model: MobilePoserNetworks, skeleton: Skeleton, path, checkpoint_sha256: str,
                            lookahead: int = DEFAULT_LOOKAHEAD) -> Path:
    """Trace the incremental step graph to an fp32 ONNX file at `path` (written beside it, then renamed)."""
    from mobileposer_export.export.card import build_model_card
    from mobileposer_export.export.onnx_export import export_onnx

    step = IncrementalStepGraph(model, skeleton, lookahead).eval()
    card = build_model_card(mode=INCREMENTAL, precision="fp32", checkpoint_sha256=checkpoint_sha256,
                            skeleton=skeleton, pruned=step.pruned, lookahead=lookahead)
    initial = incremental_initial_states(skeleton, lookahead)
    # a failed export leaves nothing half-written
    return atomic_write(Path(path), lambda tmp: export_onnx(step, initial, tmp, card))
