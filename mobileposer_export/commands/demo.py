"""`mpx demo`: the bundled default checkpoint on a built-in sequence, in all three modes."""

from __future__ import annotations

import time

import numpy as np
import torch
import typer

from reference_runtime.constants import COMBOS, MODES, site_mask
from reference_runtime.rotations import axis_angle_to_matrix

from ..checkpoints import Checkpoint, seeded_model
from ..defaults import DEMO_CHECKPOINT, resolve_checkpoint, resolve_skeleton_for
from ..reference import TorchReference


def builtin_sequence(frames: int = 150, combo: str = "lw_rp_h") -> np.ndarray:
    """A short gait-like IMU sequence: thighs and wrists swing at 1 Hz in antiphase, head steady."""
    t = np.arange(frames) / 30.0
    swing = 0.5 * np.sin(2 * np.pi * 1.0 * t)
    angles = np.stack([-0.6 * swing, 0.6 * swing, swing, -swing, 0.05 * swing], axis=1)  # lw, rw, lt, rt, head
    ori = axis_angle_to_matrix(np.stack([angles, np.zeros_like(angles), np.zeros_like(angles)], -1))
    acc = np.zeros((frames, 5, 3))
    acc[:, :, 2] = 0.3 * np.cos(2 * np.pi * t)[:, None]  # forward sway, m/s^2
    x = np.concatenate([(acc / 30.0).reshape(frames, 15), ori.reshape(frames, 45)], axis=1)
    return (x * site_mask(COMBOS[combo])).astype(np.float32)


def demo(frames: int = typer.Option(150, help="Length of the built-in sequence (30 fps).")):
    """Run the bundled default checkpoint on a built-in sequence in stream, compat and offline modes.

    Example: mpx demo
    """
    torch.set_num_threads(1)
    if DEMO_CHECKPOINT.exists():
        ckpt = resolve_checkpoint(None)
        source = str(DEMO_CHECKPOINT)
    else:
        ckpt = Checkpoint(seeded_model(1234).state_dict(), "seeded")
        source = "seeded model (seed 1234, release layout; no trained demo checkpoint bundled yet)"
    skeleton = resolve_skeleton_for(ckpt)
    imu = builtin_sequence(frames)
    typer.echo(f"checkpoint: {source}")
    typer.echo(f"skeleton:   {skeleton.name}; sequence: {frames} frames, devices lw_rp_h (left wrist, right pocket, head)")
    model = ckpt.build_model()
    header = f"{'mode':8} {'ms/frame':>9} {'distance m':>11} {'final tran (x, y, z) m':>26} {'left contact %':>15}"
    typer.echo(header)
    typer.echo("-" * len(header))
    for mode in MODES:
        ref = TorchReference(model, skeleton, mode)
        start = time.perf_counter()
        out = ref.run(imu)
        per_frame = (time.perf_counter() - start) / frames * 1000
        tran = out["tran"]
        distance = float(np.linalg.norm(np.diff(tran[:, [0, 2]], axis=0), axis=1).sum())
        left = float((out["contact_logits"][:, 0] > 0).mean() * 100)
        final = ", ".join(f"{v:+.3f}" for v in tran[-1])
        typer.echo(f"{mode:8} {per_frame:9.2f} {distance:11.3f} {final:>26} {left:15.1f}")


def register(app: typer.Typer) -> None:
    app.command()(demo)
