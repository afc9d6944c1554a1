"""Eager torch float reference of the MobilePoser pipeline, in four modes.

- compat: the release's forward_online (window by repetition, read at index 40, velocity LSTM
  over the whole window from the carried state, raw-logit contact choice and fusion weight).
- offline: the release's forward_offline (all networks over the whole sequence at once).
- stream: our design; bidirectional nets as in compat, but the velocity LSTM advances one step per
  frame on the output frame's input and the fusion uses the contact probability (sigmoid).
- incremental (issue 15): the call fed frame i outputs frame o = i - L (lookahead L). In each
  bidirectional block and each LSTM layer the forward direction carries its state after frame o - 1
  across calls and advances it over o..i (the state after o is kept); the backward direction starts
  from zero at frame i and runs down to o. Layer 1 takes layer 0's outputs at o..i, the joints net's
  outputs at o..i feed pose and contact, results are read at o. Velocity and fusion as in stream.

This module is deliberately the plain, unpruned computation: exported step graphs are checked
against it.
"""

from __future__ import annotations

import numpy as np
import torch

from torch import nn

from reference_runtime.artifacts.card import ModelCard
from reference_runtime.constants import (
    ACC_SCALE, DEFAULT_LOOKAHEAD, FPS, IMU_DIM, INCREMENTAL, LEFT_FOOT, LOOKAHEADS, N_JOINTS, OUTPUT_INDEX, OUTPUT_LAG_FRAMES,
    REFERENCE_MODES, RIGHT_FOOT, SITES, VEL_SCALE, VEL_TO_METRES_PER_FRAME, WINDOW,
)
from reference_runtime.backends.base import all_finite
from reference_runtime.backends.results import FrameResult, online_frame_index
from reference_runtime.body.skeleton import Skeleton
from reference_runtime.stream import StreamRunner

from mobileposer_export.model.kinematics import GRAVITY, contact_score, fusion_weight, online_translation_step, reduced_r6d_to_local_pose
from mobileposer_export.model.networks import MobilePoserNetworks, RNNBlock

INCREMENTAL_BLOCKS = ("joints", "pose", "contact")  # the bidirectional nets, in the order they run


def _direction(block: RNNBlock, layer: int, reverse: bool) -> nn.LSTM:
    """A one-layer, one-direction LSTM holding copies of one layer/direction of `block.rnn`'s weights."""
    h = block.hidden
    lstm = nn.LSTM(input_size=h if layer == 0 else 2 * h, hidden_size=h)
    suffix = f"_l{layer}" + ("_reverse" if reverse else "")
    with torch.no_grad():
        for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            getattr(lstm, f"{name}_l0").copy_(getattr(block.rnn, name + suffix))
    return lstm.eval()


class IncrementalBlock(nn.Module):
    """A bidirectional 2-layer RNNBlock over frames o..i with carried forward and zero backward states.

    output_o_only: compute only the output at o (the pose and contact blocks, whose outputs are read at
    o alone): layer 1's forward runs one step and the output layer one row. The same numbers at o, fewer
    steps; the eager reference keeps every row."""

    def __init__(self, block: RNNBlock, output_o_only: bool = False):
        super().__init__()
        if not block.bidirectional:
            raise ValueError("incremental evaluation is for the bidirectional blocks")
        self.output_o_only = output_o_only
        self.linear1, self.linear2 = block.linear1, block.linear2
        self.forward_layers = nn.ModuleList(_direction(block, layer, reverse=False) for layer in (0, 1))
        self.backward_layers = nn.ModuleList(_direction(block, layer, reverse=True) for layer in (0, 1))

    def zero_states(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        h = self.forward_layers[0].hidden_size
        return [(torch.zeros(1, 1, h), torch.zeros(1, 1, h)) for _ in self.forward_layers]

    def forward(self, x: torch.Tensor, carried):
        """x (L+1, 1, n_in): frames o..i; carried: per layer the forward (h, c) after frame o - 1.

        Returns the outputs at o..i, (L+1, 1, n_out) (output_o_only: at o, (1, 1, n_out)), and per layer
        the forward (h, c) after frame o.
        """
        hidden = torch.relu(self.linear1(x))  # dropout is identity in eval
        kept = []
        top = len(self.forward_layers) - 1
        for layer, (forward_lstm, backward_lstm, state) in enumerate(zip(self.forward_layers, self.backward_layers, carried)):
            forward, after_o = forward_lstm(hidden[:1], state)
            at_o_only = self.output_o_only and layer == top
            if len(hidden) > 1 and not at_o_only:  # the steps past o are recomputed next call, their state dropped
                forward = torch.cat((forward, forward_lstm(hidden[1:], after_o)[0]))
            backward = backward_lstm(hidden.flip(0))[0].flip(0)  # zero state at frame i
            hidden = torch.cat((forward, backward[:1] if at_o_only else backward), dim=-1)
            kept.append(after_o)
        return self.linear2(hidden), kept


def reference_card(mode: str, skeleton: Skeleton, lookahead: int, checkpoint_sha256: str | None = None) -> ModelCard:
    """The card of the torch reference: the facts a step graph's card states, for the eager model.
    Its `states` are empty: this backend keeps its state (window, LSTM and translation state) itself,
    none of it is fed as a graph input."""
    raw = {"fps": FPS, "window": WINDOW, "output_index": OUTPUT_INDEX, "output_lag_frames": lookahead,
           "sites": list(SITES), "acc_scale": ACC_SCALE, "vel_scale": VEL_SCALE, "mode": mode, "precision": "fp32",
           "pruned": False, "source_checkpoint_sha256": checkpoint_sha256, "skeleton": skeleton.to_dict(),
           "floor_y": skeleton.floor_y, "states": []}
    return ModelCard(mode, "fp32", lookahead, skeleton, float(skeleton.floor_y), (), raw)


class TorchReference:
    """The torch reference as a step backend (reference_runtime.backends.base.StepBackend)."""

    name = "torch"
    path = None  # no artifact: the weights of a checkpoint in memory
    precision = "fp32"

    def __init__(self, model: MobilePoserNetworks, skeleton: Skeleton, mode: str = "stream",
                 lookahead: int | None = None, checkpoint_sha256: str | None = None):
        """lookahead: frames between the newest input and the output; incremental only (default 4).
        checkpoint_sha256: where the weights came from, for the card (None: unknown)."""
        if mode not in REFERENCE_MODES:
            raise ValueError(f"unknown mode {mode!r}; expected one of {', '.join(REFERENCE_MODES)}")
        if lookahead is not None and mode != INCREMENTAL and lookahead != OUTPUT_LAG_FRAMES:
            raise ValueError(f"the {mode} mode looks {OUTPUT_LAG_FRAMES} frames ahead; "
                             f"only {INCREMENTAL} takes a lookahead")
        lookahead = DEFAULT_LOOKAHEAD if lookahead is None else lookahead
        if lookahead not in LOOKAHEADS:
            raise ValueError(f"lookahead {lookahead!r}; expected one of {', '.join(map(str, LOOKAHEADS))}")
        self.model = model.eval()
        self.skeleton = skeleton
        self.mode = mode
        self.lookahead = lookahead
        self.floor_y = skeleton.floor_y
        self.card = reference_card(mode, skeleton, lookahead, checkpoint_sha256)
        self.blocks: dict[str, IncrementalBlock] = {}
        if mode == INCREMENTAL:
            nets = (model.joints_net, model.pose_net, model.contact_net)
            self.blocks = {name: IncrementalBlock(net) for name, net in zip(INCREMENTAL_BLOCKS, nets)}
        self.reset()

    def reset(self) -> None:
        """Clear the window, the velocity LSTM state, the feet, the root height and the translation."""
        self.window: torch.Tensor | None = None  # incremental: only frames o..i
        self.velocity_state = None
        # incremental: per block, per LSTM layer, the forward (h, c) after the next output frame's predecessor
        self.forward_states = {name: block.zero_states() for name, block in self.blocks.items()}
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

    def _incremental_networks(self, frames: torch.Tensor, states: dict):
        """The bidirectional nets over frames o..i (L+1, 60), advancing the forward states in `states`."""
        x = frames.unsqueeze(1)
        # oneDNN's LSTM kernel sets itself up on every call, which dominates these runs of 1-5 steps:
        # ATen's own LSTM is about twice as fast here (the window modes keep oneDNN, faster over 45 steps)
        with torch.backends.mkldnn.flags(enabled=False, deterministic=None, allow_tf32=None, fp32_precision=None):
            joints, states["joints"] = self.blocks["joints"](x, states["joints"])
            features = torch.cat((joints, x), dim=-1)
            r6d, states["pose"] = self.blocks["pose"](features, states["pose"])
            logits, states["contact"] = self.blocks["contact"](features, states["contact"])
        return joints[:, 0], r6d[:, 0], logits[:, 0], features

    @torch.no_grad()
    def step(self, frame) -> FrameResult | None:
        """The network outputs of one frame; None, with every state left as it was, when any of them
        (states included) is not finite (the step-backend contract, reference_runtime.backends.base)."""
        if self.mode == "offline":
            raise RuntimeError("offline mode has no per-frame step; use run() over the whole sequence")
        x = torch.as_tensor(np.asarray(frame, dtype=np.float32)).reshape(1, IMU_DIM)
        incremental = self.mode == INCREMENTAL
        length = self.lookahead + 1 if incremental else WINDOW
        window = x.repeat(length, 1) if self.window is None else torch.cat((self.window[1:], x))
        if incremental:
            forward_states = dict(self.forward_states)
            joints, r6d, logits, features = self._incremental_networks(window, forward_states)
        else:
            forward_states = self.forward_states
            joints, r6d, logits, features = self._networks(window)
        read = 0 if incremental else OUTPUT_INDEX  # the row of the output frame
        if self.mode == "compat":
            velocity_out, velocity_state = self.model.velocity_net(features, self.velocity_state)
            velocity_out = velocity_out[OUTPUT_INDEX, 0]
        else:
            velocity_out, velocity_state = self.model.velocity_net(features[read:read + 1], self.velocity_state)
            velocity_out = velocity_out[0, 0]
        joints_out = joints[read].reshape(N_JOINTS, 3)
        logits_out = logits[read]
        net_root_velocity = velocity_out[0:3] / VEL_TO_METRES_PER_FRAME
        _, tran, root_y, last_feet = online_translation_step(
            joints_out, logits_out, net_root_velocity, self.last_feet, self.root_y, self.tran,
            self.floor_y, use_probability=self.mode != "compat")
        pose = reduced_r6d_to_local_pose(r6d[read:read + 1])[0]
        result = FrameResult(
            pose=pose.numpy().copy(), joints=joints_out.numpy().copy(), tran=tran.numpy().copy(),
            contact_logits=logits_out.numpy().copy(),
            joint_velocity=velocity_out.reshape(N_JOINTS, 3).numpy().copy(),
            frame_index=online_frame_index(self.calls, self.lookahead))
        carried = [*velocity_state, root_y, last_feet, *(t for layers in forward_states.values() for hc in layers for t in hc)]
        if not all_finite([result.pose, result.joints, result.tran, result.contact_logits, result.joint_velocity,
                           *(t.numpy() for t in carried)]):
            return None
        self.window, self.forward_states, self.velocity_state = window, forward_states, velocity_state
        self.tran, self.root_y, self.last_feet = tran, root_y, last_feet
        self.calls += 1
        return result

    @torch.no_grad()
    def run(self, imu) -> dict[str, np.ndarray]:
        """Outputs for a whole (T, 60) sequence from a reset, through the runtime's one stream runner
        (its RUN_KEYS; offline mode: run_sequence)."""
        return StreamRunner(self).run(imu)

    @torch.no_grad()
    def run_sequence(self, imu) -> dict[str, np.ndarray]:
        """The offline mode's outputs: all networks over the whole (T, 60) sequence at once."""
        self.reset()
        return self._run_offline(torch.from_numpy(np.asarray(imu, dtype=np.float32)))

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
            "joint_velocity": velocity_out.reshape(n, N_JOINTS, 3).numpy(),
        }
