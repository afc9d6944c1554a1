"""Runner: the convenience opener of the torch-free runtime, an exported ONNX step graph in the stream runner.

`Runner(artifact, mode=...)` takes an .onnx/.ort file or an export directory (manifest.json; the
mode's `precision` ONNX artifact, fp32 unless told otherwise), opens it with the onnxruntime step
backend (reference_runtime.backends.onnxruntime) and runs it in the one stream runner
(reference_runtime.stream), which owns the loop: reset(), step(frame, timestamp) -> FrameResult,
run(imu, timestamps) -> dict of stacked arrays. `open_artifact` opens a Core ML package the same way.
"""

from __future__ import annotations

from pathlib import Path

from reference_runtime.artifacts.manifest import verify_listed
from reference_runtime.backends.onnxruntime import OnnxRuntimeBackend
from reference_runtime.errors import InputError
from reference_runtime.stream import StreamRunner, check_physics_deadline


class Runner(StreamRunner):
    """The stream runner around the onnxruntime backend of `artifact`; `ref`, `session` and `measured`
    are the backend's (which file, its session, its measured precision)."""

    def __init__(self, artifact, mode: str | None = None, precision: str | None = None, threads: int = 1,
                 physics: bool = False, warmup_frames: int = 3, physics_deadline_ms: float | None = None):
        check_physics_deadline(physics_deadline_ms, physics)  # before the artifact is opened
        backend = OnnxRuntimeBackend(artifact, mode, precision, threads)
        self.ref, self.session, self.measured = backend.ref, backend.session, backend.measured
        super().__init__(backend, physics=physics, physics_deadline_ms=physics_deadline_ms, warmup_frames=warmup_frames)


def open_artifact(artifact, mode: str | None = None, precision: str | None = None, threads: int = 1,
                  physics: bool = False, warmup_frames: int = 3, physics_deadline_ms: float | None = None) -> StreamRunner:
    """A .mlpackage -> the Core ML backend (checked against its export's manifest when one lists it);
    anything else as Runner takes it (`threads` are onnxruntime's). Either way the stream runner around it."""
    path = Path(artifact)
    if path.suffix.lower() != ".mlpackage":
        return Runner(path, mode, precision, threads, physics, warmup_frames, physics_deadline_ms)
    from reference_runtime.backends.coreml import CoreMLBackend

    check_physics_deadline(physics_deadline_ms, physics)
    backend = CoreMLBackend(verify_listed(path))
    if mode is not None and backend.mode != mode:
        raise InputError(path, "model_card.mode", f"the artifact is a {backend.mode!r} graph, not {mode!r}")
    return StreamRunner(backend, physics=physics, physics_deadline_ms=physics_deadline_ms, warmup_frames=warmup_frames)
