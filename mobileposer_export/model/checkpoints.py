"""Loading and saving checkpoints: the release's plain state dict, Lightning checkpoints, and ours.

Every load uses torch.load(weights_only=True): a checkpoint must never run code.
"""

from __future__ import annotations

import pickle
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import torch

from reference_runtime.errors import InputError
from reference_runtime.io.files import atomic_write, existing_file, file_sha256
from reference_runtime.body.skeleton import Skeleton, skeleton_from_dict

from mobileposer_export.model.networks import MobilePoserNetworks

OWN_FORMAT = "mobileposer-export-checkpoint"
OWN_FORMAT_VERSION = 1


@dataclass
class Checkpoint:
    state_dict: dict[str, torch.Tensor]
    kind: str  # "release", "lightning" or "mobileposer-export"
    path: Path | None = None
    sha256: str = ""
    metadata: dict = field(default_factory=dict)

    def skeleton(self) -> Skeleton | None:
        """The skeleton recorded in our own format's metadata, if any."""
        data = self.metadata.get("skeleton")
        return skeleton_from_dict(data, f"{self.path}: metadata.skeleton") if data else None

    def build_model(self) -> MobilePoserNetworks:
        model = MobilePoserNetworks()
        model.load_state_dict(self.state_dict)
        return model.eval()


def check_state_dict(state_dict: dict, source) -> dict[str, torch.Tensor]:
    """Validate keys and shapes against the release layout; return a float32 copy."""
    expected = {k: tuple(v.shape) for k, v in MobilePoserNetworks().state_dict().items()}
    if not isinstance(state_dict, dict):
        raise InputError(source, "state_dict", f"expected a mapping of parameter names to tensors, got {type(state_dict).__name__}")
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    misshaped = sorted(
        f"{k} {tuple(state_dict[k].shape)} (expected {expected[k]})"
        for k in set(expected) & set(state_dict)
        if not isinstance(state_dict[k], torch.Tensor) or tuple(state_dict[k].shape) != expected[k]
    )
    if missing or unexpected or misshaped:
        parts = []
        for label, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if items:
                shown = ", ".join(items[:8]) + (f", ... ({len(items)} in all)" if len(items) > 8 else "")
                parts.append(f"{label} keys: {shown}")
        raise InputError(source, "state_dict", "not the MobilePoser release layout; " + "; ".join(parts))
    out = {}
    for k in expected:
        tensor = state_dict[k]
        if not tensor.is_floating_point():
            raise InputError(source, k, f"expected a floating-point tensor, got {tensor.dtype}")
        if not torch.isfinite(tensor).all():
            raise InputError(source, k, "contains NaN or Inf")
        out[k] = tensor.detach().to(torch.float32).clone()  # fp16 storage restores to fp32
    return out


def load_checkpoint(path) -> Checkpoint:
    path = existing_file(path, "checkpoint file")
    if path.stat().st_size == 0:
        raise InputError(path, None, "empty file (0 bytes), expected a torch checkpoint")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else "unknown reason"
        raise InputError(path, None, "refused: the file holds objects other than tensors and plain containers "
                                     f"(loaded with weights_only=True; {first_line})") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as exc:
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(path, None, f"not a readable torch checkpoint (truncated or corrupt?): {detail}") from None
    sha = file_sha256(path)
    if not isinstance(raw, dict):
        raise InputError(path, None, f"expected a dict (state dict or checkpoint), got {type(raw).__name__}")
    if raw.get("format") == OWN_FORMAT:
        version = raw.get("format_version")
        if version != OWN_FORMAT_VERSION:
            raise InputError(path, "format_version", f"expected {OWN_FORMAT_VERSION}, got {version!r}")
        metadata = raw.get("metadata", {})
        if not isinstance(metadata, dict):
            raise InputError(path, "metadata", "expected a dict")
        return Checkpoint(check_state_dict(raw.get("state_dict"), path), "mobileposer-export", path, sha, metadata)
    if "state_dict" in raw and isinstance(raw["state_dict"], dict):
        meta = {k: raw[k] for k in ("epoch", "global_step", "pytorch-lightning_version") if k in raw}
        return Checkpoint(check_state_dict(raw["state_dict"], path), "lightning", path, sha, meta)
    return Checkpoint(check_state_dict(raw, path), "release", path, sha, {})


def save_checkpoint(path, model_or_state: MobilePoserNetworks | dict, metadata: dict | None = None,
                    half: bool = False) -> Path:
    """Write our own format atomically: state dict (optionally fp16 storage) + metadata."""
    state = model_or_state.state_dict() if isinstance(model_or_state, torch.nn.Module) else model_or_state
    state = check_state_dict(dict(state), path)
    if half:
        state = {k: v.half() for k, v in state.items()}
    payload = {"format": OWN_FORMAT, "format_version": OWN_FORMAT_VERSION, "state_dict": state,
               "metadata": dict(metadata or {})}
    return atomic_write(path, lambda tmp: save_torch_file(payload, tmp))


def save_torch_file(obj, path) -> None:
    """torch.save through a file object: given a path, torch names the archive inside after the file,
    and atomic_write's temporary name is random, so the same payload came out as different bytes."""
    with open(path, "wb") as f:
        torch.save(obj, f)


def save_release_state_dict(path, model: MobilePoserNetworks) -> Path:
    return atomic_write(path, lambda tmp: save_torch_file(model.state_dict(), tmp))


def seeded_model(seed: int = 1234) -> MobilePoserNetworks:
    torch.manual_seed(seed)
    return MobilePoserNetworks().eval()
