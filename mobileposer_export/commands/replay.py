"""`mpx replay`: run a backend over an IMU sequence and write its outputs."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from reference_runtime.constants import MODES
from reference_runtime.errors import InputError
from reference_runtime.io import load_imu_sequence, save_npz

from ..backends import make_backend
from ..defaults import resolve_checkpoint, resolve_skeleton_for
from ..progress import frame_progress


def replay(
    input_npz: Path = typer.Argument(..., help="IN.npz with key `imu`: (T, 60) float32, normalised and masked."),
    out: Path = typer.Option(..., "--out", help="OUT.npz: pose, joints, tran, contact_logits, frame_index."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Checkpoint (release, Lightning or ours); default: the bundled demo."),
    skeleton: Optional[Path] = typer.Option(None, "--skeleton", help="Skeleton JSON with `parents` and 24 `rest_joints`."),
    mode: str = typer.Option("stream", "--mode", help="stream (default), compat (the release's online code) or offline."),
    backend: str = typer.Option("torch", "--backend", help="Which engine runs the model."),
    physics: bool = typer.Option(False, "--physics/--no-physics", help="Physics refinement of pose and translation."),
):
    """Replay an IMU sequence through the model.

    Example: mpx replay walk.npz --checkpoint golden/checkpoints/demo.pt --mode compat --out walk_out.npz
    """
    if mode not in MODES:
        raise InputError(None, "--mode", f"expected one of {', '.join(MODES)}, got {mode!r}")
    if physics:
        raise InputError(None, "--physics", "physics refinement is not available yet in this build")
    imu = load_imu_sequence(input_npz)
    ckpt = resolve_checkpoint(checkpoint)
    runner = make_backend(backend, mode, checkpoint=ckpt, skeleton=resolve_skeleton_for(ckpt, skeleton))
    if mode == "offline":
        outputs = runner.run(imu)
    else:
        runner.reset()
        results = [runner.step(frame) for frame in frame_progress(imu, f"replay {mode}")]
        from reference_runtime.results import stack_results
        outputs = stack_results(results)
    save_npz(out, outputs)
    typer.echo(f"wrote {out} ({len(imu)} frames, mode {mode}, backend {backend})")


def register(app: typer.Typer) -> None:
    app.command()(replay)
