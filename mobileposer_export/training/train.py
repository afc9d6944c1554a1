"""Training the four MobilePoser networks on synthesised data, with the release's losses.

Facts followed (release train.py / data.py / models/*.py):
- every module is trained on its own: joints from the IMU; pose, contact and velocity from the
  ground-truth joints plus Gaussian noise (0.04, 0.04, 0.025) concatenated with the IMU;
- each training window (125 frames) is shown under a device combination, the absent sites zeroed;
- joints: MSE + 1e-5 x temporal smoothness (L1 of second differences, summed over time);
  pose: MSE on r6d + 1e-5 x jerk (L1 of third differences) + MSE of forward-kinematics joints
  (ignored joints identity, root global); contact: BCE on logits; velocity: sum over n in
  {1, 3, 9} of the MSE of every consecutive n-frame chunk;
- AdamW (joints) / Adam (others), lr 1e-3, gradient norm clipped at 1; fine-tuning lr 5e-5,
  batch 32, translation modules (contact, velocity) left alone.
The release trains batch 256 on a GPU; the CPU default here is a smaller batch (--batch-size).

Incremental fine-tuning (mode "incremental", issue 15): beside the window losses, each step runs
`streams` sequences through the incremental mode (lookahead L) from a reset: a burn-in of random
length (no gradient) builds the carried state, then a chunk of calls is trained with truncated
backpropagation through time, each module's loss on the frames the calls output. Downstream
blocks and the velocity net take the joints net's own (detached) outputs, as the mode computes
them, so each loss still reaches only its own network. The carried forward state of each layer
evolves like one continuous LSTM over the per-call values at the output frame, and everything else
in a call is a window of L + 1 frames: a chunk of K calls runs as K batched steps per layer plus
2L + 1 steps over all K windows at once, not K x (L + 1) separate steps.

Determinism: the batch, the joint noise and dropout of step k are drawn from generators seeded
by (seed, k), so a run resumed from its saved state continues exactly as an uninterrupted one.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from reference_runtime.errors import InputError
from reference_runtime.constants import COMBOS, DEFAULT_LOOKAHEAD, N_JOINTS, REDUCED_JOINTS, SMPL_PARENTS, site_mask
from reference_runtime.io.files import atomic_write
from reference_runtime.body.rotations import matrix_to_r6d
from reference_runtime.body.skeleton import default_skeleton

from mobileposer_export.model.checkpoints import load_checkpoint, save_torch_file
from mobileposer_export.model.kinematics import reduced_r6d_to_local_pose
from mobileposer_export.model.networks import MobilePoserNetworks, RNNBlock
from mobileposer_export.synth.imu import synthesize
from mobileposer_export.synth.motion import generate
from mobileposer_export.synth.noise import NoiseModel, apply_noise

MODULES = ("joints", "pose", "contact", "velocity")
WINDOW_FRAMES = 125
JOINT_NOISE = {"pose": 0.04, "contact": 0.04, "velocity": 0.025}
SMOOTH_WEIGHT = 1e-5
VELOCITY_CHUNKS = (1, 3, 9)
TRAIN_SEED_STRIDE = 1_000_003  # sequence i of data seed s is generated with seed s * stride + i
# Sequence kinds of the training set, in turn; mixed sequences carry the transitions.
TRAIN_KINDS = ("mixed", "walk", "run", "mixed", "jumping_jacks", "squat", "lunge", "mixed", "wave", "box",
               "reach", "sit_stand", "idle", "walk")
# The locomotion fine-tune: real walking's variety (pace changes, stops, stepping in place, turns, backward
# and side steps, stairs, crouching) beside the base kinds, so these are not forgotten. The held-out
# locomotion kinds (slope, zigzag, wander: validation.evaluation.NOVEL_KINDS) are never trained on.
LOCOMOTION_TRAIN_KINDS = ("walk_varied", "mixed", "turn", "march", "walk", "backward", "sidestep", "run", "stairs",
                          "crouch_walk", "walk_varied", "squat", "sit_stand", "turn", "jumping_jacks", "box", "reach",
                          "lunge", "wave", "idle")
KIND_SETS = {"base": TRAIN_KINDS, "locomotion": LOCOMOTION_TRAIN_KINDS}
TRAIN_MODES = ("window", "incremental")


@dataclass
class TrainConfig:
    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-3
    data_seed: int = 1
    seed: int = 0
    sequences: int = 140
    seconds: float = 45.0
    window: int = WINDOW_FRAMES
    modules: tuple[str, ...] = MODULES
    threads: int = 1
    checkpoint_every: int = 100
    log_every: int = 10
    grad_clip: float = 1.0
    noise: float = 0.0  # probability that a window gets the consumer-IMU noise model
    finetune: bool = False
    init_from: str | None = None
    kinds: str = "base"  # a KIND_SETS name: the kinds of the training sequences, in turn
    mode: str = "window"  # TRAIN_MODES: window losses only, or also the incremental mode's
    lookahead: int = DEFAULT_LOOKAHEAD  # incremental: frames between the newest input and the output
    streams: int = 8  # incremental: sequences run through the mode per step
    chunk: int = 60  # incremental: calls trained per step (truncated BPTT length)
    burn_in: int = 120  # incremental: at most this many calls build the carried state first (random per step)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["modules"] = list(self.modules)
        return out


def train_sequence_seed(data_seed: int, index: int) -> int:
    return data_seed * TRAIN_SEED_STRIDE + index


def sequence_kind(index: int, kinds: str = "base") -> str:
    chosen = KIND_SETS[kinds]
    return chosen[index % len(chosen)]


@dataclass
class TrainingSample:
    imu: np.ndarray         # (T, 60) all five sites
    joints: np.ndarray      # (T, 72) root at the origin, world axes
    r6d: np.ndarray         # (T, 96) global rotations of the 16 reduced joints
    contact: np.ndarray     # (T, 2)
    velocity: np.ndarray    # (T, 72)
    rest: np.ndarray        # (24, 3) the body's rest joints
    kind: str = ""
    seed: int = 0


def make_sequence(kind: str, seconds: float, seed: int) -> TrainingSample:
    motion = generate(kind, seconds, seed)
    s = synthesize(motion.pose, motion.tran, motion.skeleton)
    t = motion.frames
    r6d = matrix_to_r6d(s["global_pose"][:, list(REDUCED_JOINTS)]).reshape(t, -1)
    return TrainingSample(s["imu"], s["joints_root"].reshape(t, -1), r6d.astype(np.float32), s["contact"],
                          s["velocity"].reshape(t, -1), motion.skeleton.rest_joints.astype(np.float32), kind, seed)


def build_dataset(data_seed: int, sequences: int, seconds: float, progress=None, kinds: str = "base") -> list[TrainingSample]:
    out = []
    indices = range(sequences) if progress is None else progress(range(sequences), "synthesising motions")
    for i in indices:
        out.append(make_sequence(sequence_kind(i, kinds), seconds, train_sequence_seed(data_seed, i)))
    return out


class WindowSampler:
    """Random windows of `window` frames, each under a random device combination (12 masks)."""

    def __init__(self, data: list[TrainingSample], window: int, noise: float = 0.0,
                 noise_model: NoiseModel = NoiseModel()):
        self.data = [d for d in data if d.imu.shape[0] >= window]
        if not self.data:
            raise ValueError(f"no training sequence has {window} frames")
        self.window = window
        self.noise, self.noise_model = noise, noise_model
        lengths = np.array([d.imu.shape[0] - window + 1 for d in self.data], dtype=np.float64)
        self.weights = lengths / lengths.sum()
        self.masks = np.stack([site_mask(c) for c in COMBOS.values()]).astype(np.float32)

    def batch(self, rng: np.random.Generator, size: int) -> dict[str, torch.Tensor]:
        seqs = rng.choice(len(self.data), size=size, p=self.weights)
        parts = {k: [] for k in ("imu", "joints", "r6d", "contact", "velocity", "rest")}
        combos = rng.integers(0, len(self.masks), size=size)
        for b, si in enumerate(seqs):
            d = self.data[si]
            start = int(rng.integers(0, d.imu.shape[0] - self.window + 1))
            sl = slice(start, start + self.window)
            imu = d.imu[sl]
            if self.noise > 0 and rng.random() < self.noise:
                imu = apply_noise(imu, rng, self.noise_model)
            parts["imu"].append(imu * self.masks[combos[b]])
            for k in ("joints", "r6d", "contact", "velocity"):
                parts[k].append(getattr(d, k)[sl])
            parts["rest"].append(d.rest)
        out = {k: torch.from_numpy(np.stack(v, axis=1 if k != "rest" else 0)) for k, v in parts.items()}
        return out  # time-major: (T, B, F); rest (B, 24, 3)


def forward_kinematics_torch(local: torch.Tensor, rest: torch.Tensor) -> torch.Tensor:
    """Joint positions (N, 24, 3), root at the origin, from local rotations (N, 24, 3, 3) and rest (N, 24, 3)."""
    glob = [local[:, 0]]
    pos = [torch.zeros_like(rest[:, 0])]
    for i in range(1, N_JOINTS):
        p = SMPL_PARENTS[i]
        glob.append(glob[p] @ local[:, i])
        pos.append(pos[p] + (glob[p] @ (rest[:, i] - rest[:, p]).unsqueeze(-1)).squeeze(-1))
    return torch.stack(pos, dim=1)


def smoothness_l1(x: torch.Tensor) -> torch.Tensor:
    """Release's temporal loss: L1 norm of second differences over features, summed over time, mean over batch."""
    acc = x[2:] + x[:-2] - 2 * x[1:-1]
    return acc.abs().sum(dim=2).sum(dim=0).mean()


def jerk_l1(x: torch.Tensor) -> torch.Tensor:
    jerk = x[3:] - 3 * x[2:-1] + 3 * x[1:-2] - x[:-3]
    return jerk.abs().sum(dim=2).sum(dim=0).mean()


def velocity_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Sum over n of the MSE of each whole n-frame chunk (frames past the last whole chunk unused)."""
    t = pred.shape[0]
    total = pred.new_zeros(())
    for n in VELOCITY_CHUNKS:
        covered = (t // n) * n
        sq = (pred[:covered] - target[:covered]).square()
        # every chunk has n frames, so the sum of the chunks' means is the covered sum over n * B * F
        total = total + sq.sum() / (n * pred.shape[1] * pred.shape[2])
    return total


def joints_loss(pred: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    return nn.functional.mse_loss(pred, joints) + SMOOTH_WEIGHT * smoothness_l1(pred)


def pose_loss(pred: torch.Tensor, r6d: torch.Tensor, joints: torch.Tensor, rest: torch.Tensor) -> torch.Tensor:
    """r6d MSE + jerk + MSE of the forward-kinematics joints; time-major (T, B, F), rest (B, 24, 3)."""
    mse = nn.functional.mse_loss
    t, b, _ = pred.shape
    loss = mse(pred, r6d) + SMOOTH_WEIGHT * jerk_l1(pred)
    local = reduced_r6d_to_local_pose(pred.reshape(t * b, -1))
    rest = rest.unsqueeze(0).expand(t, -1, -1, -1).reshape(t * b, N_JOINTS, 3)
    fk = forward_kinematics_torch(local, rest).reshape(t, b, -1)
    return loss + mse(fk, joints)


def module_losses(model: MobilePoserNetworks, batch: dict[str, torch.Tensor], modules, generator: torch.Generator):
    """The release's loss of each requested module on one batch (time-major tensors)."""
    imu, joints = batch["imu"], batch["joints"]
    losses = {}

    def noisy(sigma):
        return joints + torch.randn(joints.shape, generator=generator, device=joints.device) * sigma

    if "joints" in modules:
        pred, _ = model.joints_net(imu)
        losses["joints"] = joints_loss(pred, joints)
    if "pose" in modules:
        pred, _ = model.pose_net(torch.cat((noisy(JOINT_NOISE["pose"]), imu), dim=-1))
        losses["pose"] = pose_loss(pred, batch["r6d"], joints, batch["rest"])
    if "contact" in modules:
        pred, _ = model.contact_net(torch.cat((noisy(JOINT_NOISE["contact"]), imu), dim=-1))
        losses["contact"] = nn.functional.binary_cross_entropy_with_logits(pred, batch["contact"])
    if "velocity" in modules:
        pred, _ = model.velocity_net(torch.cat((noisy(JOINT_NOISE["velocity"]), imu), dim=-1))
        losses["velocity"] = velocity_loss(pred, batch["velocity"])
    return losses


def _lstm_steps(x: torch.Tensor, rnn: nn.LSTM, suffix: str, state):
    """One layer/direction of `rnn` (weights named by suffix, e.g. "_l1_reverse") over x (S, N, n_in)
    from state (h, c), each (N, H) (None: zeros). Returns every step's h and c, each (S, N, H): the
    state after each step is what the incremental mode carries (nn.LSTM returns only the last)."""
    w_hh = getattr(rnn, "weight_hh" + suffix)
    pre = nn.functional.linear(x, getattr(rnn, "weight_ih" + suffix), getattr(rnn, "bias_ih" + suffix))
    pre = pre + getattr(rnn, "bias_hh" + suffix)
    if state is None:
        h = c = x.new_zeros(x.shape[1], w_hh.shape[1])
    else:
        h, c = state
    hs, cs = [], []
    for gates in pre:  # torch's gate order: input, forget, cell, output
        i, f, g, o = (gates + h @ w_hh.t()).chunk(4, dim=-1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        hs.append(h)
        cs.append(c)
    return torch.stack(hs), torch.stack(cs)


def incremental_block(block: RNNBlock, windows: torch.Tensor, carried):
    """A bidirectional 2-layer block in the incremental mode over K calls at once.

    windows (L+1, K, B, n_in): each call's frames o..i; carried: per layer the forward (h, c) (each
    (B, H)) after the first call's frame o - 1, or None after a reset. Returns the outputs at o..i of
    every call (L+1, K, B, n_out) and per layer the forward state after the last call's frame o."""
    rows, k, b, _ = windows.shape
    hidden = block.dropout(torch.relu(block.linear1(windows)))
    kept = []
    for layer in (0, 1):
        rnn, h = block.rnn, block.hidden
        # the carried state: one continuous LSTM over the calls' values at their output frame
        h_o, c_o = _lstm_steps(hidden[0], rnn, f"_l{layer}", None if carried is None else carried[layer])
        forward = [h_o.reshape(1, k * b, h)]
        if rows > 1:  # frames past o, from each call's state after o (recomputed by the next call)
            flat = hidden[1:].reshape(rows - 1, k * b, -1)
            forward.append(_lstm_steps(flat, rnn, f"_l{layer}", (h_o.reshape(k * b, h), c_o.reshape(k * b, h)))[0])
        backward = _lstm_steps(hidden.flip(0).reshape(rows, k * b, -1), rnn, f"_l{layer}_reverse", None)[0].flip(0)
        hidden = torch.cat((torch.cat(forward), backward), dim=-1).reshape(rows, k, b, 2 * h)
        kept.append((h_o[-1], c_o[-1]))
    return block.linear2(hidden), kept


def incremental_outputs(model: MobilePoserNetworks, imu: torch.Tensor, lookahead: int, state=None,
                        detach_joints: bool = False):
    """The incremental mode's network outputs (torch_backend.TorchReference, mode "incremental") for
    K consecutive calls of B streams at once, differentiable.

    imu (K, B, 60): the frames fed by the calls; state: what the previous chunk returned, or None
    after a reset (the window repeats the first frame, as in the release). detach_joints: the
    downstream nets take the joints net's outputs without a gradient (each loss reaches only its
    own network). Returns per call the outputs at its output frame, {joints (K, B, 72), r6d (K, B, 96),
    logits (K, B, 2), velocity (K, B, 72)}, and the state to continue from."""
    if state is None:
        state = {"frames": imu[:1].expand(lookahead, -1, -1), "blocks": {}, "velocity": None}
    seq = torch.cat((state["frames"], imu))
    windows = seq.unfold(0, lookahead + 1, 1).permute(3, 0, 1, 2)  # (L+1, K, B, 60): call k's frames o..i
    blocks = state["blocks"]
    joints, carried_joints = incremental_block(model.joints_net, windows, blocks.get("joints"))
    features = torch.cat((joints.detach() if detach_joints else joints, windows), dim=-1)
    r6d, carried_pose = incremental_block(model.pose_net, features, blocks.get("pose"))
    logits, carried_contact = incremental_block(model.contact_net, features, blocks.get("contact"))
    velocity, velocity_state = model.velocity_net(features[0], state["velocity"])
    out = {"joints": joints[0], "r6d": r6d[0], "logits": logits[0], "velocity": velocity}
    return out, {"frames": seq[seq.shape[0] - lookahead:], "velocity": velocity_state,
                 "blocks": {"joints": carried_joints, "pose": carried_pose, "contact": carried_contact}}


def detached(state):
    """The carried state without its history: truncated backpropagation through time."""
    if isinstance(state, torch.Tensor):
        return state.detach()
    if isinstance(state, dict):
        return {k: detached(v) for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(detached(v) for v in state)
    return state


def incremental_losses(model: MobilePoserNetworks, batch: dict[str, torch.Tensor], modules, lookahead: int,
                       burn_in: int) -> dict[str, torch.Tensor]:
    """Each module's loss over the calls after the first `burn_in` of streams reset at the batch's first
    frame; the calls of the burn-in only build the carried state (no gradient)."""
    state = None
    if burn_in > 0:
        with torch.no_grad():
            _, state = incremental_outputs(model, batch["imu"][:burn_in], lookahead, detach_joints=True)
    out, _ = incremental_outputs(model, batch["imu"][burn_in:], lookahead, detached(state), detach_joints=True)
    calls = torch.arange(burn_in, batch["imu"].shape[0])
    frames = (calls - lookahead).clamp(min=0)  # the frame each call outputs (warm-up calls: frame 0)
    target = {k: batch[k][frames] for k in ("joints", "r6d", "contact", "velocity")}
    losses = {}
    if "joints" in modules:
        losses["incremental_joints"] = joints_loss(out["joints"], target["joints"])
    if "pose" in modules:
        losses["incremental_pose"] = pose_loss(out["r6d"], target["r6d"], target["joints"], batch["rest"])
    if "contact" in modules:
        losses["incremental_contact"] = nn.functional.binary_cross_entropy_with_logits(out["logits"], target["contact"])
    if "velocity" in modules:
        losses["incremental_velocity"] = velocity_loss(out["velocity"], target["velocity"])
    return losses


def module_parameters(model: MobilePoserNetworks, name: str):
    return {"joints": model.joints_net, "pose": model.pose_net, "contact": model.contact_net,
            "velocity": model.velocity_net}[name].parameters()


def make_optimizers(model: MobilePoserNetworks, modules, lr: float) -> dict[str, torch.optim.Optimizer]:
    out = {}
    for name in modules:
        cls = torch.optim.AdamW if name == "joints" else torch.optim.Adam
        out[name] = cls(module_parameters(model, name), lr=lr)
    return out


def pick_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


@dataclass
class TrainResult:
    model: MobilePoserNetworks
    step: int
    history: list[dict] = field(default_factory=list)
    seconds: float = 0.0  # wall time of this call (a resumed run: since it resumed)
    resumed_from: int = 0  # step the run continued from (0: from scratch)


def checkpoint_metadata(config: TrainConfig, step: int, history: list[dict]) -> dict:
    """What a checkpoint records of its training: a function of the run's inputs only (no wall-clock
    time, which the train command's manifest records), so a rerun writes the same bytes."""
    return {"training": {"config": config.to_dict(), "step": step,
                         "last_losses": history[-1] if history else {},
                         "data": {"generator": "mobileposer_export.synth.motion (procedural)",
                                  "sequence_seeds": f"data_seed * {TRAIN_SEED_STRIDE} + i, i < {config.sequences}",
                                  "kinds": list(KIND_SETS[config.kinds])}},
            "skeleton": default_skeleton().to_dict()}


def save_training_state(path: Path, model, optimizers, step: int, config: TrainConfig, history):
    """Everything needed to resume: fp32 weights, optimiser state, step, config and loss history (no
    wall-clock time: the same run writes the same state)."""
    state = {"model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
             "optimizers": {k: o.state_dict() for k, o in optimizers.items()}, "step": step,
             "config": json.dumps(config.to_dict()), "history": json.dumps(history)}
    atomic_write(path, lambda tmp: save_torch_file(state, tmp))


def train(config: TrainConfig, state_path: Path | None = None, device: str = "auto", resume: bool = False,
          data: list[TrainingSample] | None = None, progress=None, log=None) -> TrainResult:
    """Train (or fine-tune) for config.steps steps; saves the resumable state every checkpoint_every steps."""
    torch.set_num_threads(config.threads)
    dev = pick_device(device)
    torch.manual_seed(config.seed)  # the initial weights
    model = MobilePoserNetworks()
    if config.init_from:
        model.load_state_dict(load_checkpoint(config.init_from).state_dict)
    model.to(dev).train()
    optimizers = make_optimizers(model, config.modules, config.lr)
    start, history = 0, []
    if resume and state_path is not None and Path(state_path).is_file():
        state = torch.load(state_path, map_location=dev, weights_only=True)
        model.load_state_dict(state["model"])
        saved = json.loads(state["config"])
        keys = ("data_seed", "seed", "batch_size", "window", "sequences", "seconds", "noise", "kinds", "mode",
                "lookahead", "streams", "chunk", "burn_in")
        for key in keys:
            was = saved.get(key, TrainConfig.__dataclass_fields__[key].default)  # older states lack newer keys
            if was != getattr(config, key):
                raise InputError(state_path, f"config.{key}", f"the saved run has {was!r}, this one {getattr(config, key)!r}: "
                                                              "resume with the same setting, or name another --state")
        for name, opt in optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
        start, history = int(state["step"]), json.loads(state["history"])
    if data is None:
        data = build_dataset(config.data_seed, config.sequences, config.seconds, progress, config.kinds)
    sampler = WindowSampler(data, config.window, config.noise)
    incremental = config.mode == "incremental"
    if incremental:  # each stream: up to burn_in calls before the trained chunk
        stream_sampler = WindowSampler(data, config.burn_in + config.chunk, config.noise)
    began = time.perf_counter()
    steps = range(start, config.steps)
    if progress is not None:
        steps = progress(steps, "training", total=config.steps - start)
    for step in steps:
        rng = np.random.default_rng([config.seed, step])
        torch.manual_seed(config.seed * 1_000_003 + step)  # dropout of this step
        noise_gen = torch.Generator(device=dev).manual_seed(config.seed * 7_919 + step)
        losses = {}
        if config.batch_size > 0:  # incremental may train on its own losses only (batch size 0)
            batch = {k: v.to(dev) for k, v in sampler.batch(rng, config.batch_size).items()}
            losses = module_losses(model, batch, config.modules, noise_gen)
        if incremental:
            stream_rng = np.random.default_rng([config.seed, step, 1])
            streams = {k: v.to(dev) for k, v in stream_sampler.batch(stream_rng, config.streams).items()}
            burn_in = int(stream_rng.integers(0, config.burn_in + 1))
            # the stream resets burn_in calls before the chunk
            streams = {k: v if k == "rest" else v[config.burn_in - burn_in:] for k, v in streams.items()}
            losses.update(incremental_losses(model, streams, config.modules, config.lookahead, burn_in))
        for opt in optimizers.values():
            opt.zero_grad(set_to_none=True)
        sum(losses.values()).backward()
        for name in config.modules:
            nn.utils.clip_grad_norm_(module_parameters(model, name), config.grad_clip)
            optimizers[name].step()
        done = step + 1
        if done % config.log_every == 0 or done == config.steps:
            entry = {"step": done, **{k: round(v.item(), 6) for k, v in losses.items()}}
            history.append(entry)
            if log is not None:
                log(entry, time.perf_counter() - began)
        if state_path is not None and (done % config.checkpoint_every == 0 or done == config.steps):
            save_training_state(state_path, model, optimizers, done, config, history)
    model.eval()
    return TrainResult(model.cpu(), config.steps, history, time.perf_counter() - began, start)
