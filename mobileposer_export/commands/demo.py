"""`mpx demo`: the bundled default checkpoint on a built-in sequence, in every mode of the float reference."""

from __future__ import annotations

import time

import numpy as np
import torch
import typer

from reference_runtime.constants import COMBOS, DEFAULT_LOOKAHEAD, FPS, INCREMENTAL, REFERENCE_MODES, site_mask
from reference_runtime.body.skeleton import default_skeleton

from mobileposer_export.model.checkpoints import Checkpoint, seeded_model
from mobileposer_export.defaults import DEMO_CHECKPOINT, resolve_checkpoint, resolve_skeleton_for
from mobileposer_export.model.torch_backend import TorchReference
from mobileposer_export.synth.imu import synthesize
from mobileposer_export.synth.motion import generate


DEMO_MOTION_SEED = 3  # not a training seed: those are data_seed * 1_000_003 + i with data_seed >= 1


def builtin_sequence(frames: int = 150, combo: str = "lw_rp_h") -> tuple[np.ndarray, np.ndarray]:
    """A procedural walk on the default skeleton through the virtual-IMU synthesis.

    Returns the (frames, 60) model input for the device combination and the true translation.
    """
    motion = generate("walk", frames / FPS, DEMO_MOTION_SEED, skeleton=default_skeleton())
    synth = synthesize(motion.pose[:frames], motion.tran[:frames], motion.skeleton)
    return (synth["imu"] * site_mask(COMBOS[combo])).astype(np.float32), synth["tran"]


def demo(frames: int = typer.Option(150, help="Length of the built-in sequence (30 fps).")):
    """Run the bundled default checkpoint on a built-in sequence in stream, compat, offline and incremental modes.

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
    imu, true_tran = builtin_sequence(frames)
    typer.echo(f"checkpoint: {source}")
    true_distance = float(np.linalg.norm(np.diff(true_tran[:, [0, 2]], axis=0), axis=1).sum())
    typer.echo(f"skeleton:   {skeleton.name}; sequence: {frames} frames of a procedural walk "
               f"({true_distance:.2f} m travelled), devices lw_rp_h (left wrist, right pocket, head)")
    model = ckpt.build_model()
    header = f"{'mode':16} {'ms/frame':>9} {'distance m':>11} {'final tran (x, y, z) m':>26} {'left contact %':>15}"
    typer.echo(header)
    typer.echo("-" * len(header))
    for mode in REFERENCE_MODES:
        ref = TorchReference(model, skeleton, mode)
        label = f"{mode} L={DEFAULT_LOOKAHEAD}" if mode == INCREMENTAL else mode
        start = time.perf_counter()
        out = ref.run(imu)
        per_frame = (time.perf_counter() - start) / frames * 1000
        tran = out["tran"]
        distance = float(np.linalg.norm(np.diff(tran[:, [0, 2]], axis=0), axis=1).sum())
        left = float((out["contact_logits"][:, 0] > 0).mean() * 100)
        final = ", ".join(f"{v:+.3f}" for v in tran[-1])
        typer.echo(f"{label:16} {per_frame:9.2f} {distance:11.3f} {final:>26} {left:15.1f}")


def register(app: typer.Typer) -> None:
    app.command()(demo)
