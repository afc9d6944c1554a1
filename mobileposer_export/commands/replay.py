"""`mpx replay`: run a backend over an IMU sequence and write its outputs."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer

from reference_runtime.constants import INCREMENTAL, LOOKAHEADS, REFERENCE_MODES
from reference_runtime.errors import InputError
from reference_runtime.frontend.faults import NAN_POLICIES, FrameGuard
from reference_runtime.io.files import check_output_path, load_imu_sequence, print_json, save_npz
from reference_runtime.backends.results import OUTPUT_KEYS, flags_array, stack_results
from reference_runtime.body.skeleton import load_skeleton

from mobileposer_export.backends import backend_for_artifact, make_backend
from mobileposer_export.defaults import resolve_checkpoint, resolve_skeleton_for
from mobileposer_export.progress import frame_progress
from mobileposer_export.cli_options import JsonFlag, PickedFormat, PickedPrecision


def replay(
    input_npz: Path = typer.Argument(..., help="IN.npz with key `imu`: (T, 60) float32, normalised and masked."),
    out: Path = typer.Option(..., "--out", help="OUT.npz: pose, joints, tran, contact_logits, frame_index (and flags with --physics); the same input writes the same bytes."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Checkpoint (release, Lightning or ours); default: the bundled demo."),
    skeleton: Optional[Path] = typer.Option(None, "--skeleton", help="Skeleton JSON with `parents` and 24 `rest_joints` (with --artifact: must match the baked-in one)."),
    mode: Optional[str] = typer.Option(None, "--mode", help="stream (default), compat (the release's online code), offline or incremental "
                                                            "(carried forward state, --lookahead frames ahead); an artifact has its own mode."),
    lookahead: Optional[int] = typer.Option(None, "--lookahead", help="incremental only: frames between the newest input and the output, 0-4 (default 4, "
                                                                      "the release's latency); each costs 33.3 ms of latency. With --artifact: "
                                                                      "picks (and checks) the exported graph's."),
    backend: Optional[str] = typer.Option(None, "--backend", help="torch (default), onnx or coreml (these two run --artifact)."),
    artifact: Optional[Path] = typer.Option(None, "--artifact", help="Exported step graph: .onnx, .ort or .mlpackage, or an export directory (from mpx export)."),
    precision: PickedPrecision = None,
    fmt: PickedFormat = None,
    physics: bool = typer.Option(False, "--physics/--no-physics", help="Physics refinement of pose and translation."),
    nan: str = typer.Option("refuse", "--nan", help="NaN/Inf in IN.npz: refuse (exit 2 naming the first) or hold "
                                                     "(each bad site keeps its last good values, as the runtime does; OUT.npz gets `flags`)."),
    physics_deadline_ms: Optional[float] = typer.Option(
        None, "--physics-deadline-ms", metavar="MS",
        help="With --physics: each frame's QP gets at most MS ms of wall time, else that frame falls back "
             "(flag physics_deadline); makes results depend on machine load. Default: no deadline."),
    as_json: JsonFlag = False,
):
    """Replay an IMU sequence through the model.

    Examples:
      mpx replay walk.npz --checkpoint golden/checkpoints/demo.pt --mode compat --out walk_out.npz
      mpx replay walk.npz --artifact exports/demo/compat_fp32.onnx --out walk_onnx.npz
      mpx replay walk.npz --artifact exports/demo --mode stream --precision int8 --out walk_int8.npz
      mpx replay walk.npz --mode incremental --lookahead 2 --out walk_inc2.npz
      mpx replay walk.npz --artifact exports/inc --mode incremental --precision int8 --out walk_inc_int8.npz
    """
    if mode is not None and mode not in REFERENCE_MODES:
        raise InputError(None, "--mode", f"expected one of {', '.join(REFERENCE_MODES)}, got {mode!r}")
    if lookahead is not None and mode != INCREMENTAL:
        raise InputError(None, "--lookahead", "applies to --mode incremental only (the other modes look 4 frames ahead)")
    if lookahead is not None and lookahead not in LOOKAHEADS:
        raise InputError(None, "--lookahead", f"expected one of {', '.join(map(str, LOOKAHEADS))}, got {lookahead}")
    if physics and mode == "offline":
        raise InputError(None, "--physics", "physics refines frame by frame; use --mode stream or compat")
    if nan not in NAN_POLICIES:
        raise InputError(None, "--nan", f"expected one of {', '.join(NAN_POLICIES)}, got {nan!r}")
    from reference_runtime.stream import check_physics_deadline
    check_physics_deadline(physics_deadline_ms, physics)
    check_output_path(out, (input_npz, checkpoint, artifact, skeleton))
    imu = load_imu_sequence(input_npz, finite=nan == "refuse")
    flags = None
    if nan == "hold":
        imu, flags = _hold_bad_sites(imu)
    if artifact is None and (precision is not None or fmt is not None):
        raise InputError(None, "--precision" if precision is not None else "--format",
                         "picks an exported artifact; give --artifact FILE_OR_DIR")
    if artifact is not None:
        if backend == "torch":
            raise InputError(None, "--backend", "the torch backend runs a checkpoint, not --artifact; use onnx or coreml")
        if mode == "offline":
            raise InputError(None, "--mode", "exported step graphs are online (stream, compat or incremental); "
                                             "offline has no step graph")
        from reference_runtime.artifacts.card import ARTIFACT_FORMATS, ONNX_FORMATS, resolve_artifact
        formats = {"onnx": ONNX_FORMATS, "coreml": ("coreml",)}.get(backend, tuple(ARTIFACT_FORMATS))
        artifact = resolve_artifact(artifact, mode, precision, fmt, formats, lookahead).path
        backend = backend or backend_for_artifact(artifact)
        runner = make_backend(backend, mode, skeleton=load_skeleton(skeleton) if skeleton is not None else None,
                              artifact=artifact, physics=physics, physics_deadline_ms=physics_deadline_ms)
        if lookahead is not None and runner.lookahead != lookahead:
            raise InputError(artifact, "model_card.lookahead", f"is {runner.lookahead}; --lookahead asked for {lookahead}")
    else:
        backend = backend or "torch"
        if backend != "torch":
            raise InputError(None, "--artifact", f"the {backend} backend needs --artifact PATH (an exported step graph)")
        ckpt = resolve_checkpoint(checkpoint)
        runner = make_backend(backend, mode or "stream", checkpoint=ckpt, skeleton=resolve_skeleton_for(ckpt, skeleton),
                              lookahead=lookahead, physics=physics, physics_deadline_ms=physics_deadline_ms)
    mode = runner.mode
    label = f"{mode}, lookahead {runner.lookahead}" if mode == INCREMENTAL else mode
    step_flags = None
    if mode == "offline":
        whole = runner.run(imu)
        outputs = {key: whole[key] for key in OUTPUT_KEYS}
    else:
        runner.reset()
        results = [runner.step(frame) for frame in frame_progress(imu, f"replay {mode}")]
        outputs = stack_results(results)
        step_flags = [r.flags for r in results] if physics else None
    if flags is not None or step_flags is not None:
        # the input guard's flags (--nan hold), then physics_fallback / physics_deadline, as the runtime writes them
        outputs["flags"] = flags_array([(flags[i] if flags else []) + (step_flags[i] if step_flags else [])
                                        for i in range(len(imu))])
    save_npz(out, outputs)
    if as_json:
        print_json({"out": str(out), "frames": len(imu), "mode": mode,
                    "lookahead": runner.lookahead if mode == INCREMENTAL else None, "backend": backend,
                    "artifact": None if artifact is None else str(artifact),
                    "precision": getattr(runner, "precision", None), "physics": physics})
        return
    typer.echo(f"wrote {out} ({len(imu)} frames, mode {label}, backend {backend}{', physics' if physics else ''})")


def _hold_bad_sites(imu: np.ndarray):
    """The runtime's input guard over the whole sequence: clean frames and each frame's `held:`/`masked:` flags."""
    guard = FrameGuard()
    flags = [[] for _ in range(len(imu))]
    clean = np.stack([guard.sanitise(frame, frame_flags).copy() for frame, frame_flags in zip(imu, flags)])
    return clean, flags


def register(app: typer.Typer) -> None:
    app.command()(replay)
