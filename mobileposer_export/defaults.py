"""Where the bundled default checkpoint lives, and how a checkpoint option is resolved."""

from __future__ import annotations

from pathlib import Path

from reference_runtime.body.skeleton import Skeleton, load_skeleton, default_skeleton

from mobileposer_export.model.checkpoints import Checkpoint, load_checkpoint

REPO_ROOT = Path(__file__).resolve().parent.parent
GOLDEN_DIR = REPO_ROOT / "golden"
DEMO_CHECKPOINT = GOLDEN_DIR / "checkpoints" / "demo.pt"


def resolve_checkpoint(path=None) -> Checkpoint:
    """The given checkpoint, else the bundled demo checkpoint."""
    return load_checkpoint(Path(path) if path is not None else DEMO_CHECKPOINT)


def resolve_skeleton_for(checkpoint: Checkpoint, skeleton_path=None) -> Skeleton:
    """--skeleton wins; else the skeleton recorded in the checkpoint; else the built-in default."""
    if skeleton_path is not None:
        return load_skeleton(skeleton_path)
    return checkpoint.skeleton() or default_skeleton()
