"""Multiply-adds per frame of each online mode, counted from the layer sizes (issue 15's evidence).

An LSTM step of hidden size h on an input of n floats costs 4h(n + h) multiply-adds (four gates), a
linear layer n_in * n_out per row; element-wise work (activations, cell update) is not counted.

pruned=False counts what TorchReference computes. pruned=True counts only what the output frame
needs, exactly (no approximation):
- window modes: what export.step_graph's pruned StepGraph runs (pose/contact top layer forward over
  indices 0..40, backward over 44..40; their output layer, and compat's velocity output, at 40 only);
- incremental: what export.incremental_graph's pruned IncrementalStepGraph runs: pose/contact output
  layer at o only and their top layer forward one step (only its step at o is read). The joints net's
  layer-0 forward could advance one step per call (its outputs at o..i-1 are the previous call's), but
  not on the first call, whose frames o..i are all frame 0: a static graph would need a branch for it.
"""

from __future__ import annotations

from reference_runtime.constants import DEFAULT_LOOKAHEAD, INCREMENTAL, OUTPUT_INDEX, WINDOW

from mobileposer_export.model.networks import MobilePoserNetworks, RNNBlock


def lstm_step(n_in: int, hidden: int) -> int:
    return 4 * hidden * (n_in + hidden)


def _block(block: RNNBlock, rows: int, layer0_forward: int, layer0_backward: int, layer1_forward: int,
           layer1_backward: int, out_rows: int) -> int:
    h = block.hidden
    layer1_in = h * (2 if block.bidirectional else 1)
    return (rows * block.linear1.in_features * h
            + (layer0_forward + layer0_backward) * lstm_step(h, h)
            + (layer1_forward + layer1_backward) * lstm_step(layer1_in, h)
            + out_rows * block.linear2.in_features * block.linear2.out_features)


def multiply_adds_per_frame(model: MobilePoserNetworks, mode: str, lookahead: int = DEFAULT_LOOKAHEAD,
                            pruned: bool = True) -> dict[str, int]:
    """Multiply-adds of one step call, per network and in total ('total')."""
    joints, pose, contact, velocity = model.joints_net, model.pose_net, model.contact_net, model.velocity_net
    if mode == INCREMENTAL:
        n = lookahead + 1  # frames o..i
        top_forward = 1 if pruned else n
        parts = {
            "joints": _block(joints, n, n, n, n, n, n),  # all L + 1 outputs feed the other nets
            "pose": _block(pose, n, n, n, top_forward, n, 1 if pruned else n),
            "contact": _block(contact, n, n, n, top_forward, n, 1 if pruned else n),
        }
    else:
        w = WINDOW
        top_forward, top_backward = (OUTPUT_INDEX + 1, WINDOW - OUTPUT_INDEX) if pruned else (w, w)
        out_rows = 1 if pruned else w
        parts = {
            "joints": _block(joints, w, w, w, w, w, w),  # all 45 outputs feed the other nets
            "pose": _block(pose, w, w, w, top_forward, top_backward, out_rows),
            "contact": _block(contact, w, w, w, top_forward, top_backward, out_rows),
        }
    # the velocity LSTM is unidirectional: one step per frame, except compat's whole window
    steps = WINDOW if mode == "compat" else 1
    velocity_out = 1 if pruned or mode != "compat" else WINDOW
    parts["velocity"] = _block(velocity, steps, steps, 0, steps, 0, velocity_out)
    parts["total"] = sum(parts.values())
    return parts
