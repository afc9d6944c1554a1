"""One factory for every backend; all of them expose reset(), step(frame) and run(imu)."""

from __future__ import annotations

from pathlib import Path

from reference_runtime.errors import InputError
from reference_runtime.body.skeleton import Skeleton, skeleton_from_dict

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
                 skeleton: Skeleton | None = None, artifact=None, lookahead: int | None = None):
    """mode None: the torch backend's default (stream) or the artifact's own mode.

    lookahead: frames of look-ahead of the torch backend's incremental mode (None: its default).

    With an artifact, `skeleton` (when given) must be the one baked into the artifact.
    """
    if backend == "torch":
        if checkpoint is None:
            raise InputError(None, "--checkpoint", "the torch backend needs a checkpoint")
        return TorchReference(checkpoint.build_model(), skeleton, mode or "stream", lookahead)
    if backend not in BACKENDS:
        raise InputError(None, "--backend", f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if artifact is None:
        raise InputError(None, "--artifact", f"the {backend} backend runs an exported artifact; pass --artifact PATH")
    if backend_for_artifact(artifact) != backend:
        raise InputError(artifact, None, f"the {backend} backend cannot run this artifact type")
    if backend == "onnx":
        # the project's torch-free runtime owns the ORT state loop (io_binding, fault handling)
        from reference_runtime.runner import Runner
        runner = Runner(artifact)
        card = runner.card.raw
    else:
        from reference_runtime.backends.coreml_mil import CoreMLBackend
        runner = CoreMLBackend(artifact)
        card = runner.card
    if mode is not None and mode != runner.mode:
        raise InputError(artifact, "model_card.mode", f"the artifact is a {runner.mode} step graph; --mode asked for {mode}")
    if skeleton is not None:
        baked = skeleton_from_dict(card.get("skeleton"), f"{artifact}: model_card.skeleton")
        if not skeleton.same_as(baked):
            raise InputError(artifact, "model_card.skeleton",
                             f"--skeleton {skeleton.name!r} differs from the skeleton baked into the artifact "
                             f"({baked.name!r}); re-export with that skeleton instead")
    return runner
