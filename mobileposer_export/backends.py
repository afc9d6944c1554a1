"""One factory for every backend; all of them expose reset(), step(frame) and run(imu)."""

from __future__ import annotations

from reference_runtime.errors import InputError

from .checkpoints import Checkpoint
from .reference import TorchReference
from reference_runtime.skeleton import Skeleton

BACKENDS = ("torch",)


def make_backend(backend: str, mode: str, checkpoint: Checkpoint | None = None, skeleton: Skeleton | None = None,
                 artifact=None):
    if backend == "torch":
        if checkpoint is None:
            raise InputError(None, "--checkpoint", "the torch backend needs a checkpoint")
        return TorchReference(checkpoint.build_model(), skeleton, mode)
    raise InputError(None, "--backend", f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
