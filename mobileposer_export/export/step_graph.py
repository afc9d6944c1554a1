"""The per-frame step graph: one call per IMU frame, every piece of memory an explicit state tensor.

`StepGraph` is what gets traced for ONNX and Core ML (iOS17). `StatefulStepGraph` holds the same
states (of this graph or of the incremental one) as registered buffers updated in place, for Core ML's
native MLState (iOS18).

Pruning (exact, not approximate): results are only read at window index 40, so
- the final linear layers of pose, contact and velocity run at index 40 only;
- in the bidirectional pose and contact nets the last LSTM layer's forward direction runs over
  indices 0..40 and its backward direction over 44..40 only (outputs past 40 are never read);
- the joints net still runs in full: all 45 of its outputs feed the other nets;
- in compat the velocity LSTM still runs all 45 steps, because its state is carried.
`pruned=False` keeps the plain computation (what TorchReference does) to measure the saving.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from reference_runtime.constants import IMU_DIM, N_JOINTS, OUTPUT_INDEX, VEL_TO_METRES_PER_FRAME, WINDOW, WINDOW_MODES
from reference_runtime.body.skeleton import Skeleton
from reference_runtime.artifacts.card import initial_state

from mobileposer_export.model.kinematics import online_translation_step, reduced_r6d_to_local_pose
from mobileposer_export.model.networks import MobilePoserNetworks, RNNBlock

PAST = WINDOW - 1  # frames the window state keeps between calls


@dataclass(frozen=True)
class StateSpec:
    name: str       # the state's own name (also the ONNX input name)
    output: str     # the ONNX output that carries its next value
    shape: tuple[int, ...]


# Fixed order: the graph's state inputs and outputs follow it, and so does the model card.
STATE_SPECS: tuple[StateSpec, ...] = (
    StateSpec("window", "window_next", (PAST, IMU_DIM)),
    StateSpec("started", "started_next", (1,)),
    StateSpec("vel_h", "vel_h_next", (2, 1, 256)),
    StateSpec("vel_c", "vel_c_next", (2, 1, 256)),
    StateSpec("last_feet", "last_feet_next", (2, 3)),
    StateSpec("root_y", "root_y_next", (1,)),
    StateSpec("tran_prev", "tran", (3,)),
)
RESULT_OUTPUTS: tuple[str, ...] = ("pose", "joints", "tran", "contact_logits", "joint_velocity")
RESULT_SHAPES = {"pose": (N_JOINTS, 3, 3), "joints": (N_JOINTS, 3), "tran": (3,), "contact_logits": (2,),
                 "joint_velocity": (N_JOINTS, 3)}


def step_output_names(specs: tuple[StateSpec, ...]) -> tuple[str, ...]:
    """A step graph's outputs for its states `specs`: the results, then every next state (tran doubles
    as the next tran_prev). The window and the incremental graphs follow it."""
    return RESULT_OUTPUTS + tuple(s.output for s in specs if s.output != "tran")


OUTPUT_NAMES: tuple[str, ...] = step_output_names(STATE_SPECS)
INPUT_NAMES: tuple[str, ...] = ("imu",) + tuple(s.name for s in STATE_SPECS)


def initial_states(skeleton: Skeleton) -> dict[str, np.ndarray]:
    """Initial value of every state, in STATE_SPECS order."""
    return {s.name: initial_state(s.name, s.shape, skeleton) for s in STATE_SPECS}


def example_inputs(initial: dict[str, np.ndarray]) -> tuple[torch.Tensor, ...]:
    """Tracing inputs: a zero frame and the initial states, in INPUT_NAMES order."""
    return (torch.zeros(1, IMU_DIM),) + tuple(torch.from_numpy(initial[s.name].copy()) for s in STATE_SPECS)


def _single_layer(block: RNNBlock, layer: int, reverse: bool, bidirectional: bool = False) -> nn.LSTM:
    """A one-layer LSTM holding (copies of) one layer/direction of `block.rnn`'s weights."""
    h = block.hidden
    in_size = h if layer == 0 else h * (2 if block.bidirectional else 1)
    lstm = nn.LSTM(input_size=in_size, hidden_size=h, num_layers=1, bidirectional=bidirectional)
    suffixes = [("", "_reverse")] if bidirectional else [("_reverse" if reverse else "",)]
    src = dict(block.rnn.named_parameters())
    with torch.no_grad():
        for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            for own_suffix, src_suffix in zip(("", "_reverse"), suffixes[0]):
                getattr(lstm, f"{name}_l0{own_suffix}").copy_(src[f"{name}_l{layer}{src_suffix}"])
    return lstm.eval()


class _PrunedBidirectional(nn.Module):
    """A bidirectional 2-layer RNNBlock evaluated only at window index 40."""

    def __init__(self, block: RNNBlock):
        super().__init__()
        self.linear1 = block.linear1
        self.layer0 = _single_layer(block, 0, reverse=False, bidirectional=True)
        self.layer1_forward = _single_layer(block, 1, reverse=False)
        self.layer1_backward = _single_layer(block, 1, reverse=True)
        self.linear2 = block.linear2
        self.register_buffer("tail_reversed", torch.arange(WINDOW - 1, OUTPUT_INDEX - 1, -1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (45, 1, n_in) -> (1, n_out), the output at index 40."""
        hidden = torch.relu(self.linear1(x))
        layer0, _ = self.layer0(hidden)
        forward, _ = self.layer1_forward(layer0[: OUTPUT_INDEX + 1])
        backward, _ = self.layer1_backward(layer0.index_select(0, self.tail_reversed))
        # forward's last step and backward's last step both sit at index 40
        out = torch.cat((forward[OUTPUT_INDEX], backward[WINDOW - 1 - OUTPUT_INDEX]), dim=-1)
        return self.linear2(out)


class _FullBidirectional(nn.Module):
    """The plain computation: the whole block over the window, then index 40."""

    def __init__(self, block: RNNBlock):
        super().__init__()
        self.block = block

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out, _ = self.block(x)
        return out[OUTPUT_INDEX]


class OnlineStep(nn.Module):
    """What every online step graph holds of the skeleton: the floor height and the rest feet (where the
    feet start)."""

    def __init__(self, skeleton: Skeleton):
        super().__init__()
        self.floor_y = float(skeleton.floor_y)
        self.register_buffer("rest_feet", torch.from_numpy(skeleton.rest_feet.astype(np.float32)), persistent=False)


class StepGraph(OnlineStep):
    """One online step: (imu, *states) -> (pose, joints, tran, contact_logits, joint_velocity, *next states)."""

    def __init__(self, model: MobilePoserNetworks, skeleton: Skeleton, mode: str, pruned: bool = True):
        super().__init__(skeleton)
        if mode not in WINDOW_MODES:
            raise ValueError(f"this step graph is for the window modes {WINDOW_MODES}, not {mode!r}")
        model = model.eval()
        self.mode = mode
        self.pruned = pruned
        self.joints_net = model.joints_net
        wrap = _PrunedBidirectional if pruned else _FullBidirectional
        self.pose_net = wrap(model.pose_net)
        self.contact_net = wrap(model.contact_net)
        self.velocity_net = model.velocity_net

    def forward(self, imu, window, started, vel_h, vel_c, last_feet, root_y, tran_prev):
        running = started > 0.5
        full = torch.cat((window, imu), dim=0)
        # first call: the release fills the window by repeating the first frame
        full = torch.where(running, full, imu.expand(WINDOW, IMU_DIM))
        # ...and the feet start at rest; so all-zero states are a valid start (Core ML zero-fills MLState)
        last_feet = torch.where(running, last_feet, self.rest_feet)
        x = full.unsqueeze(1)
        joints_all, _ = self.joints_net(x)
        features = torch.cat((joints_all, x), dim=-1)
        r6d = self.pose_net(features)
        logits = self.contact_net(features).reshape(2)
        velocity_block = self.velocity_net
        if self.mode == "compat":
            vel_hidden = torch.relu(velocity_block.linear1(features))
            vel_seq, (vel_h_next, vel_c_next) = velocity_block.rnn(vel_hidden, (vel_h, vel_c))
            vel_at_output = vel_seq[OUTPUT_INDEX] if self.pruned else None
        else:
            vel_hidden = torch.relu(velocity_block.linear1(features[OUTPUT_INDEX:OUTPUT_INDEX + 1]))
            vel_seq, (vel_h_next, vel_c_next) = velocity_block.rnn(vel_hidden, (vel_h, vel_c))
            vel_at_output = vel_seq[0] if self.pruned else None
        if self.pruned:
            joint_velocity = velocity_block.linear2(vel_at_output).reshape(N_JOINTS, 3)
        else:
            all_velocity = velocity_block.linear2(vel_seq)
            joint_velocity = all_velocity[OUTPUT_INDEX if self.mode == "compat" else 0].reshape(N_JOINTS, 3)
        joints = joints_all[OUTPUT_INDEX].reshape(N_JOINTS, 3)
        net_root_velocity = joint_velocity[0] / VEL_TO_METRES_PER_FRAME
        _, tran, root_y_next, feet = online_translation_step(
            joints, logits, net_root_velocity, last_feet, root_y, tran_prev, self.floor_y,
            use_probability=self.mode == "stream")
        pose = reduced_r6d_to_local_pose(r6d.reshape(1, -1))[0]
        started_next = torch.ones_like(started)
        return (pose, joints, tran, logits, joint_velocity,
                full[1:], started_next, vel_h_next, vel_c_next, feet, root_y_next)


def split_fp16(value: torch.Tensor) -> torch.Tensor:
    """(2, *shape): value as a sum of two float16-representable parts (about 22 significant bits)."""
    high = value.to(torch.float16).to(torch.float32)
    low = (value - high).to(torch.float16).to(torch.float32)
    return torch.stack((high, low))


def join_fp16(parts: torch.Tensor) -> torch.Tensor:
    return parts[0] + parts[1]


class StatefulStepGraph(nn.Module):
    """A step graph (window or incremental) with every state a registered buffer updated in place
    (Core ML MLState, iOS18). `step` takes (imu, *states in `specs` order) and returns
    step_output_names(specs).

    Core ML states hold float16 only. Rounding the window, the LSTM state and the running translation
    to float16 on every frame would make the fp32 model drift from the explicit-state one, so each
    state is kept as a high and a low float16 part (STATEFUL_ENCODING) and joined back to float32
    before use.
    """

    def __init__(self, step: nn.Module, initial: dict[str, np.ndarray], specs: tuple[StateSpec, ...] = STATE_SPECS):
        super().__init__()
        self.step = step
        self.specs = specs
        for s in specs:
            self.register_buffer(s.name, split_fp16(torch.from_numpy(np.asarray(initial[s.name], np.float32).copy())))

    def forward(self, imu):
        outputs = dict(zip(step_output_names(self.specs),
                           self.step(imu, *(join_fp16(getattr(self, s.name)) for s in self.specs))))
        # slice assignment (not copy_ on the buffer itself): the form Core ML's converter turns into
        # in-place state writes
        for s in self.specs:
            getattr(self, s.name)[:] = split_fp16(outputs[s.output])
        return tuple(outputs[name] for name in RESULT_OUTPUTS)


STATEFUL_ENCODING = "fp16_high_low"  # state value = float32(part 0) + float32(part 1)


def stateful_states_entry(specs: tuple[StateSpec, ...] = STATE_SPECS) -> list[dict]:
    # Core ML zero-fills new MLState buffers; the graph reads started == 0 as the first call
    return [{"name": s.name, "shape": [2, *s.shape], "dtype": "float16", "encoding": STATEFUL_ENCODING,
             "initial": "zeros"} for s in specs]
