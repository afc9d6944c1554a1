"""The four networks of MobilePoser, with the release's exact state-dict keys and shapes.

All LSTMs are time-major and always run over full-length windows (no packed sequences):
the step graphs exported later need exactly this computation.
"""

from __future__ import annotations

import torch
from torch import nn

from reference_runtime.constants import IMU_DIM, N_JOINTS, REDUCED_JOINTS

JOINT_FEATURES = N_JOINTS * 3
NET_INPUT = JOINT_FEATURES + IMU_DIM  # 132: predicted joints, then IMU


class RNNBlock(nn.Module):
    """Linear -> ReLU -> Dropout -> 2-layer LSTM -> Linear, as in every released network."""

    def __init__(self, n_in: int, n_out: int, hidden: int, bidirectional: bool = True, dropout: float = 0.4):
        super().__init__()
        self.rnn = nn.LSTM(input_size=hidden, hidden_size=hidden, num_layers=2, bidirectional=bidirectional)
        self.linear1 = nn.Linear(n_in, hidden)
        self.linear2 = nn.Linear(hidden * (2 if bidirectional else 1), n_out)
        self.dropout = nn.Dropout(dropout)

    @property
    def hidden(self) -> int:
        return self.rnn.hidden_size

    @property
    def bidirectional(self) -> bool:
        return self.rnn.bidirectional

    def forward(self, x: torch.Tensor, state=None):
        """x: (T, B, n_in). Returns (T, B, n_out) and the LSTM's final (h, c)."""
        hidden = self.dropout(torch.relu(self.linear1(x)))
        out, state = self.rnn(hidden, state)
        return self.linear2(out), state


class _Wrapped(nn.Module):
    """Holds one block under the attribute name the release used, so keys match its layout."""

    def __init__(self, attr: str, block: RNNBlock):
        super().__init__()
        self.attr = attr
        setattr(self, attr, block)

    @property
    def block(self) -> RNNBlock:
        return getattr(self, self.attr)


class MobilePoserNetworks(nn.Module):
    """joints (60 -> 72), pose (132 -> 96 r6d), foot contact (132 -> 2 logits), velocity (132 -> 72)."""

    def __init__(self):
        super().__init__()
        self.pose = _Wrapped("pose", RNNBlock(NET_INPUT, len(REDUCED_JOINTS) * 6, 256))
        self.joints = _Wrapped("joints", RNNBlock(IMU_DIM, JOINT_FEATURES, 256))
        self.foot_contact = _Wrapped("footcontact", RNNBlock(NET_INPUT, 2, 64))
        self.velocity = _Wrapped("vel", RNNBlock(NET_INPUT, JOINT_FEATURES, 256, bidirectional=False))

    @property
    def joints_net(self) -> RNNBlock:
        return self.joints.block

    @property
    def pose_net(self) -> RNNBlock:
        return self.pose.block

    @property
    def contact_net(self) -> RNNBlock:
        return self.foot_contact.block

    @property
    def velocity_net(self) -> RNNBlock:
        return self.velocity.block


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
