"""One factory for every backend: a step backend (reference_runtime.backends.base) in the stream runner."""

from __future__ import annotations

from pathlib import Path

from reference_runtime.errors import InputError
from reference_runtime.body.skeleton import Skeleton
from reference_runtime.stream import StreamRunner, check_physics_deadline

from mobileposer_export.model.checkpoints import Checkpoint
from mobileposer_export.model.torch_backend import TorchReference

BACKENDS = ("torch", "onnx", "coreml")


def backend_for_artifact(artifact) -> str:
    """The backend that runs an exported artifact, from its form: .onnx/.ort -> onnx, .mlpackage -> coreml."""
    suffix = Path(artifact).suffix.lower()
    if suffix in (".onnx", ".ort"):
        return "onnx"
    if suffix == ".mlpackage":
        return "coreml"
    raise InputError(artifact, None, "unknown artifact type; expected a .onnx, .ort or .mlpackage")


def make_backend(backend: str, mode: str | None, checkpoint: Checkpoint | None = None,
                 skeleton: Skeleton | None = None, artifact=None, lookahead: int | None = None,
                 physics: bool = False, physics_deadline_ms: float | None = None) -> StreamRunner:
    """The StreamRunner (reset / step / run) around the backend. mode None: the torch backend's
    default (stream) or the artifact's own mode.

    lookahead: frames of look-ahead of the torch backend's incremental mode (None: its default).
    physics, physics_deadline_ms: physics refinement, the same for every backend (StreamRunner).

    With an artifact, `skeleton` (when given) must be the one baked into the artifact.
    """
    check_physics_deadline(physics_deadline_ms, physics)
    if backend == "torch":
        if checkpoint is None:
            raise InputError(None, "--checkpoint", "the torch backend needs a checkpoint")
        reference = TorchReference(checkpoint.build_model(), skeleton, mode or "stream", lookahead,
                                   checkpoint_sha256=checkpoint.sha256 or None)
        return StreamRunner(reference, physics=physics, physics_deadline_ms=physics_deadline_ms)
    if backend not in BACKENDS:
        raise InputError(None, "--backend", f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if artifact is None:
        raise InputError(None, "--artifact", f"the {backend} backend runs an exported artifact; pass --artifact PATH")
    if backend_for_artifact(artifact) != backend:
        raise InputError(artifact, None, f"the {backend} backend cannot run this artifact type")
    if backend == "onnx":
        from reference_runtime.runner import Runner
        runner = Runner(artifact, physics=physics, physics_deadline_ms=physics_deadline_ms)
    else:
        from reference_runtime.backends.coreml import CoreMLBackend
        runner = StreamRunner(CoreMLBackend(artifact), physics=physics, physics_deadline_ms=physics_deadline_ms)
    if mode is not None and mode != runner.mode:
        raise InputError(artifact, "model_card.mode", f"the artifact is a {runner.mode} step graph; --mode asked for {mode}")
    if skeleton is not None:
        baked = runner.skeleton
        if not skeleton.same_as(baked):
            raise InputError(artifact, "model_card.skeleton",
                             f"--skeleton {skeleton.name!r} differs from the skeleton baked into the artifact "
                             f"({baked.name!r}); re-export with that skeleton instead")
    return runner
