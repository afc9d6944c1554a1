"""Torch-free command line of the runtime: numpy + onnxruntime (+ osqp for --physics) only.

  python -m reference_runtime replay IN.npz --artifact DIR_OR_ARTIFACT [--mode stream|compat|incremental]
      [--lookahead L] [--precision P] [--format onnx|ort|coreml] --out OUT.npz
  python -m reference_runtime replay --recording REC.npz|REC.csv --artifact DIR --out OUT.npz \\
      [--calib-reference DEV:START:END --calib-tpose START:END | --calibration CALIB.json] \\
      [--placement DEV=SITE ...] [--sync START:END] [--save-calibration CALIB.json] [--save-input IMU.npz]
  python -m reference_runtime info DIR_OR_ONNX [--mode stream|compat|incremental] [--precision P] [--format onnx|ort|coreml]
  python -m reference_runtime bench --artifact DIR_OR_ONNX [--mode] [--precision] [--format] [--frames 600]
      [--threads 1] [--physics]

An export directory's artifact is picked by --mode (default stream), --precision (default fp32),
--format (default .onnx, else .ort, else .mlpackage) and, for incremental, --lookahead, by
artifacts.card.resolve_artifact; a file must be what they name. A Core ML package runs in the numpy MIL interpreter (no coremltools, no torch).

IN.npz holds `imu` (T, 60) float32 (normalised, masked model input) and optionally `timestamps`
(T,) seconds, which enables gap handling. NaN/Inf values are refused (exit 2, first bad index), as
by `mpx replay`; `--nan hold` instead holds the site's last good values and flags the frame
(`held:<site>`, the fault rules in faults.py). A recording (format in frontend.py) goes through the device front end
first; calibration periods come from the options or from the recording itself.
OUT.npz: pose, joints, tran, contact_logits, frame_index (as `mpx replay`) plus `flags` (T,) strings,
each frame's flags joined by commas. Exit codes: 0 ok, 2 bad input (one line naming file and field).
The same input gives the same OUT.npz bytes (physics stops on iterations, not on the clock, unless
--physics-deadline-ms asks for a deadline; frames that miss it are flagged physics_deadline).
Long inputs stream: IN.npz is read in chunks and OUT.npz written as it goes, so memory stays flat
with length; progress goes to stderr (a line per tenth off a terminal).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from reference_runtime.constants import IMU_DIM, LOOKAHEADS, ONLINE_MODES
from reference_runtime.errors import InputError, one_line_warnings
from reference_runtime.frontend.faults import NAN_POLICIES
from reference_runtime.io.interrupts import INTERRUPTS, exit_code, sigterm_raises
from reference_runtime.io.files import check_output_path, print_json, require_array, save_npz

# per-frame outputs of replay: row shape and dtype (flags are written as text)
REPLAY_FIELDS = {"pose": ((24, 3, 3), np.float32), "joints": ((24, 3), np.float32), "tran": ((3,), np.float32),
                 "contact_logits": ((2,), np.float32), "frame_index": ((), np.int64)}


def _window_arg(text: str, option: str, with_device: bool):
    parts = text.split(":")
    if len(parts) != (3 if with_device else 2):
        raise InputError(None, option, f"expected {'DEVICE:' if with_device else ''}START:END seconds, got {text!r}")
    try:
        window = (float(parts[-2]), float(parts[-1]))
    except ValueError:
        raise InputError(None, option, f"expected numbers for START and END, got {text!r}") from None
    if not window[1] > window[0]:
        raise InputError(None, option, f"expected END > START, got {text!r}")
    return (parts[0], window) if with_device else window


def _placement_arg(items) -> dict[str, str]:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise InputError(None, "--placement", f"expected DEVICE=SITE, got {item!r}")
        name, site = item.split("=", 1)
        out[name] = site
    return out


def _load_imu_input(path: Path, stack: ExitStack, nan: str):
    """(frames, chunks of imu (n, 60) float32, optional timestamps). NaN/Inf are refused with
    nan="refuse" (checked in a first pass, before any frame is computed), held and flagged by the
    runtime with nan="hold". imu is read chunk by chunk while `stack` is open; timestamps whole."""
    from reference_runtime.io.streaming import NpzArray, checked_chunks

    imu = stack.enter_context(NpzArray(path, "imu"))
    # the header's shape, before any row is read (require_array checks each chunk's values)
    if len(imu.shape) != 2:
        raise InputError(path, "imu", f"expected 2 dimensions, got shape {imu.shape}")
    if imu.shape[1] != IMU_DIM:
        raise InputError(path, "imu", f"expected shape (T, {IMU_DIM}), got {imu.shape}")
    if nan == "refuse":
        with NpzArray(path, "imu") as values:
            offset = 0
            for chunk in values.chunks():
                require_array({"imu": chunk}, "imu", path, finite=False)  # numbers first (dtype, not complex)
                bad = np.argwhere(~np.isfinite(chunk))
                if len(bad):
                    raise InputError(path, "imu", f"contains NaN or Inf (first at index ({offset + int(bad[0][0])}, "
                                                  f"{int(bad[0][1])})); --nan hold holds and flags such frames instead")
                offset += len(chunk)
    if imu.shape[0] == 0:
        raise InputError(path, "imu", "expected at least one frame, got 0")
    timestamps = None
    try:
        with NpzArray(path, "timestamps") as stamps:
            timestamps = require_array({"timestamps": stamps.read_all()}, "timestamps", path, ndim=1).astype(np.float64)
    except InputError as exc:
        if not (exc.field == "timestamps" and exc.problem.startswith("missing")):
            raise
    if timestamps is not None and timestamps.shape[0] != imu.shape[0]:
        raise InputError(path, "timestamps", f"expected {imu.shape[0]} values (one per frame), got {timestamps.shape[0]}")
    chunks = (chunk.astype(np.float32) for chunk in checked_chunks(imu, shape_tail=(IMU_DIM,), ndim=2, finite=False))
    return imu.shape[0], chunks, timestamps


def _frontend_input(args):
    from reference_runtime.frontend.recording import (
        calibrate, estimate_clock_offsets, load_calibration, load_recording, shift_clocks, to_model_input,
    )

    recording = load_recording(args.recording, _placement_arg(args.placement))
    offsets = {}
    if args.sync:
        offsets = estimate_clock_offsets(recording, _window_arg(args.sync, "--sync", False), args.sync_reference)
        recording = shift_clocks(recording, offsets)
    if args.calibration is not None:
        calibration = load_calibration(args.calibration)
    else:
        device, window = (_window_arg(args.calib_reference, "--calib-reference", True)
                          if args.calib_reference else (None, None))
        tpose = _window_arg(args.calib_tpose, "--calib-tpose", False) if args.calib_tpose else None
        calibration = calibrate(recording, device, window, tpose)
    if args.save_calibration is not None:
        calibration.save(args.save_calibration)
    frontend = to_model_input(recording, calibration)
    if args.save_input is not None:
        save_npz(args.save_input, {"imu": frontend.imu, "timestamps": frontend.times, "present": frontend.present})
    return frontend.imu, None, frontend.flags, {k: round(v, 6) for k, v in offsets.items()}


def _runner(args, **options):
    """The stream runner of the artifact (.onnx, .ort or .mlpackage) --artifact, --mode, --precision
    and --format pick."""
    from reference_runtime.artifacts.card import ARTIFACT_FORMATS, resolve_artifact
    from reference_runtime.runner import open_artifact

    picked = resolve_artifact(args.artifact, args.mode, args.precision, args.format, tuple(ARTIFACT_FORMATS),
                              args.lookahead)
    runner = open_artifact(picked.path, mode=args.mode, precision=args.precision, **options)
    if args.lookahead is not None and runner.lookahead != args.lookahead:
        raise InputError(picked.path, "model_card.lookahead", f"is {runner.lookahead}; --lookahead asked for {args.lookahead}")
    return runner


def replay(args) -> dict:
    from reference_runtime.backends.results import FLAG_SEPARATOR
    from reference_runtime.stream import STAGES
    from reference_runtime.io.streaming import NpzStreamWriter, Progress

    if (args.input is None) == (args.recording is None):
        raise InputError(None, "IN.npz", "give exactly one input: IN.npz (model input) or --recording REC")
    inputs = (args.input, args.recording, args.artifact, args.calibration)
    check_output_path(args.out, inputs)
    for option, path in (("--save-calibration", args.save_calibration), ("--save-input", args.save_input)):
        if path is not None:
            check_output_path(path, inputs + (args.out,), option=option)
    runner = _runner(args, threads=args.threads, physics=args.physics, physics_deadline_ms=args.physics_deadline_ms)
    with ExitStack() as stack:
        if args.recording is not None:  # the front end works on the whole recording
            imu, timestamps, input_flags, clock_offsets = _frontend_input(args)
            frames, chunks = len(imu), [imu]
        else:
            clock_offsets, input_flags = {}, None
            frames, chunks, timestamps = _load_imu_input(args.input, stack, args.nan)
        runner.reset()
        counts: Counter = Counter()
        progress = Progress(frames, f"replay {runner.mode}")
        out = stack.enter_context(NpzStreamWriter(args.out, frames, REPLAY_FIELDS, text_fields=("flags",)))
        i = 0
        for chunk in chunks:
            for frame in chunk:
                result = runner.step(frame, None if timestamps is None else timestamps[i])
                flags = (input_flags[i] if input_flags is not None else []) + result.flags
                for key in REPLAY_FIELDS:
                    out.add(key, getattr(result, key))
                out.add_text("flags", FLAG_SEPARATOR.join(flags))
                counts.update(flag.split(":")[0] for flag in flags)
                i += 1
                progress.update(i)
        out.finish()
    return {"out": str(args.out), "frames": frames, "mode": runner.mode, "artifact": str(runner.backend.path),
            "threads": args.threads, "physics": bool(args.physics),
            "ms_per_frame": {s: round(runner.stage_seconds[s] / frames * 1000, 4) for s in STAGES},
            "flag_counts": dict(sorted(counts.items())), "estimated_clock_offsets_s": clock_offsets}


def info(args) -> dict:
    runner = _runner(args, warmup_frames=0)
    card = runner.card.raw
    # the precision the graph measures (a "mixed" card over an all-fp32 graph printed "mixed"), and the card's
    return {"artifact": str(runner.backend.path), "mode": card["mode"], "precision": runner.precision,
            "card_precision": card.get("precision"),
            "skeleton": card["skeleton"].get("name"), "floor_y": card["floor_y"],
            "states": [{"name": s.name, "shape": list(s.shape)} for s in runner.card.states],
            "source_checkpoint_sha256": card.get("source_checkpoint_sha256"),
            "exporter_versions": card.get("exporter_versions"),
            "warnings": [w for w in (getattr(runner.backend, "saturation_warning", None),) if w]}


def swinging_imu(frames: int) -> np.ndarray:
    """Model input of a smooth swinging motion on all five sites (timing only; not a pose test)."""
    from reference_runtime.body.rotations import axis_angle_to_matrix

    t = np.arange(frames)[:, None] / 30.0
    phase = np.arange(5)[None, :]
    angles = 0.6 * np.sin(2 * np.pi * (0.5 + 0.2 * phase) * t + phase)
    axes = np.stack([angles, 0.5 * angles, np.zeros_like(angles)], axis=-1)
    acc = 0.05 * np.stack([np.sin(2 * np.pi * t + phase), np.cos(2 * np.pi * t + phase), np.zeros_like(angles)], -1)
    return np.concatenate([acc.reshape(frames, 15), axis_angle_to_matrix(axes).reshape(frames, 45)], 1).astype(np.float32)


def bench(args) -> dict:
    """Per-stage milliseconds per frame of the runner (mean and percentiles), after warm-up."""
    from reference_runtime.comparator.latency import interleaved_samples, runtime_stages
    from reference_runtime.io.streaming import Progress

    if args.frames < 1:
        raise InputError(None, "--frames", f"expected at least 1, got {args.frames}")
    runner = _runner(args, threads=args.threads, physics=args.physics)
    imu = swinging_imu(args.frames)
    runner.reset()
    progress = Progress(args.frames, f"bench {runner.mode}")

    def rows(frames):
        for i in frames:
            yield i
            progress.update(i + 1)

    cpu_start = time.process_time()
    per_stage = interleaved_samples(imu, {"runner": runtime_stages(runner)}, 0, rows)["runner"]
    cpu_ms = (time.process_time() - cpu_start) / args.frames * 1000
    return {"artifact": str(runner.backend.path), "mode": runner.mode, "frames": args.frames, "threads": args.threads,
            "physics": bool(args.physics), "cpu_ms_per_frame": round(cpu_ms, 3),
            "ms_per_frame": {s: {"mean": round(float(v.mean()), 3), "p50": round(float(np.percentile(v, 50)), 3),
                                 "p95": round(float(np.percentile(v, 95)), 3),
                                 "p99": round(float(np.percentile(v, 99)), 3)} for s, v in per_stage.items()}}


def _picking_args(parser) -> None:
    from reference_runtime.artifacts.card import ARTIFACT_FORMATS
    from reference_runtime.artifacts.config import EXPORT_PRECISIONS

    parser.add_argument("--mode", choices=ONLINE_MODES, default=None,
                        help="which graph of an export directory (default stream); checked against a file's card")
    parser.add_argument("--lookahead", type=int, choices=LOOKAHEADS, default=None,
                        help="incremental only: which lookahead's graph (default: the one exported); checked against a file's card")
    parser.add_argument("--precision", choices=EXPORT_PRECISIONS, default=None,
                        help="which precision of an export directory (default fp32); checked against a file's manifest")
    parser.add_argument("--format", choices=tuple(ARTIFACT_FORMATS), default=None,
                        help="onnx, ort or coreml from an export directory (default: .onnx, else .ort, else .mlpackage)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m reference_runtime",
                                     description="Torch-free MobilePoser runtime (numpy + onnxruntime).")
    commands = parser.add_subparsers(dest="command", required=True)
    rp = commands.add_parser("replay", help="run an exported step graph over an IMU sequence or a recording")
    rp.add_argument("input", nargs="?", type=Path, help="IN.npz with `imu` (T, 60) [and `timestamps` (T,)]")
    rp.add_argument("--artifact", required=True, type=Path, help="an .onnx, .ort or .mlpackage step graph, or an export directory")
    _picking_args(rp)
    rp.add_argument("--out", required=True, type=Path, help="OUT.npz")
    rp.add_argument("--physics", action=argparse.BooleanOptionalAction, default=False, help="physics refinement")
    rp.add_argument("--physics-deadline-ms", type=float, default=None, metavar="MS",
                    help="with --physics: each frame's QP gets at most MS ms of wall time, else that frame falls "
                         "back (flag physics_deadline); makes results depend on machine load (default: no deadline)")
    rp.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    rp.add_argument("--nan", choices=NAN_POLICIES, default="refuse",
                    help="NaN/Inf in IN.npz: refuse (default, exit 2 naming the first) or hold the last good values, flagged")
    rp.add_argument("--recording", type=Path, help="raw device recording, REC.npz or REC.csv (see frontend.py)")
    rp.add_argument("--placement", action="append", metavar="DEV=SITE", help="override a device's body site")
    rp.add_argument("--calibration", type=Path, help="calibration JSON (instead of the calibration periods)")
    rp.add_argument("--calib-reference", metavar="DEV:START:END",
                    help="device held aligned with the body frame, and when (common-clock seconds)")
    rp.add_argument("--calib-tpose", metavar="START:END", help="T-pose period (common-clock seconds)")
    rp.add_argument("--sync", metavar="START:END",
                    help="estimate the devices' clock offsets from one jump in this period (added to the file's)")
    rp.add_argument("--sync-reference", metavar="DEV", help="clock the --sync offsets are relative to "
                                                             "(default: the calibration reference device)")
    rp.add_argument("--save-calibration", type=Path, help="write the calibration used to this JSON file")
    rp.add_argument("--save-input", type=Path, help="write the front end's model input (imu, timestamps, present)")
    rp.add_argument("--json", action="store_true", help="print a JSON summary (flag counts, ms per frame)")
    rp.set_defaults(handler=replay)
    bp = commands.add_parser("bench", help="time the runner per stage on a built-in motion (JSON)")
    bp.add_argument("--artifact", required=True, type=Path)
    _picking_args(bp)
    bp.add_argument("--frames", type=int, default=600)
    bp.add_argument("--threads", type=int, default=1)
    bp.add_argument("--physics", action=argparse.BooleanOptionalAction, default=False)
    bp.set_defaults(handler=bench, json=True)
    ip = commands.add_parser("info", help="print an artifact's model card summary (JSON)")
    ip.add_argument("artifact", type=Path)
    _picking_args(ip)
    ip.set_defaults(handler=info, json=True)
    return parser


def main(argv: list[str] | None = None) -> None:
    one_line_warnings()
    args = build_parser().parse_args(argv)
    if getattr(args, "threads", 1) < 1:
        print("error: --threads: expected at least 1", file=sys.stderr)
        sys.exit(2)
    try:
        with sigterm_raises():
            summary = args.handler(args)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except INTERRUPTS as exc:  # Ctrl-C or SIGTERM: cleanup has run; one line, the shell's exit code
        print("terminated" if exit_code(exc) == 143 else "interrupted", file=sys.stderr)
        sys.exit(exit_code(exc))
    if args.json:
        print_json(summary)
    else:
        flags = ", ".join(f"{k} {v}" for k, v in summary["flag_counts"].items()) or "none"
        print(f"wrote {summary['out']} ({summary['frames']} frames, mode {summary['mode']}, "
              f"{summary['ms_per_frame']['total']:.2f} ms/frame; flags: {flags})")
    sys.exit(0)
