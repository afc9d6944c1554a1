"""Compare two backends (float vs quantized, torch vs exported) over IMU sequences, in pose space."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from reference_runtime.artifacts.manifest import artifact_digest
from reference_runtime.comparator.budgets import budget_name, budget_section
from reference_runtime.comparator.harness import ImuSequence, evaluate
from reference_runtime.constants import COMBOS, IMU_DIM, INCREMENTAL, N_SITES
from reference_runtime.errors import InputError
from reference_runtime.artifacts.manifest import load_manifest
from reference_runtime.io.files import load_npz, require_array

from mobileposer_export.backends import make_backend
from mobileposer_export.defaults import GOLDEN_DIR, resolve_skeleton_for
from mobileposer_export.model.checkpoints import load_checkpoint

ARTIFACT_BACKENDS = {".onnx": "onnx", ".ort": "onnx", ".mlpackage": "coreml"}


def combo_of(imu: np.ndarray) -> str:
    """Name of the device combination whose sites carry data (a list when it is not a trained combo)."""
    present = tuple(i for i in range(N_SITES)
                    if np.any(imu[:, 3 * i:3 * i + 3]) or np.any(imu[:, 15 + 9 * i:15 + 9 * i + 9]))
    for name, sites in COMBOS.items():
        if sites == present:
            return name
    return "sites" + "".join(map(str, present))


def load_sequence(path) -> ImuSequence:
    path = Path(path)
    data = load_npz(path)
    imu = require_array(data, "imu", path, shape_tail=(IMU_DIM,), ndim=2).astype(np.float32)
    if len(imu) == 0:
        raise InputError(path, "imu", "expected at least one frame, got 0")
    frame_kinds = None
    kind = "unknown"
    if "kind" in data:
        kinds = np.asarray(data["kind"]).astype(str).reshape(-1)
        if kinds.size == len(imu):
            frame_kinds = kinds
            values, counts = np.unique(kinds, return_counts=True)
            kind = str(values[counts.argmax()]) if len(values) == 1 else "mixed"
        else:
            kind = str(kinds[0]) if kinds.size else "unknown"
    combo = combo_of(imu)
    if "combo" in data:
        stored = np.asarray(data["combo"]).reshape(-1)
        if stored.size != 1:
            raise InputError(path, "combo", f"expected one device-combination name, got {stored.size} values")
        combo = str(stored[0])
    return ImuSequence(path.stem, imu, kind, combo, frame_kinds, str(path))


def default_sequences() -> list[Path]:
    """The golden model-input sequences, as MANIFEST.json lists them (sequences/ also holds the raw
    device recording the front end turns into one of them)."""
    from reference_runtime.io.files import read_json

    manifest_path = GOLDEN_DIR / "MANIFEST.json"
    if not manifest_path.is_file():
        raise InputError(GOLDEN_DIR / "sequences", None, "no golden sequences found; pass --sequences FILE.npz ...")
    entries = read_json(manifest_path, "golden manifest").get("sequences", [])
    return [GOLDEN_DIR / "sequences" / f"{entry['name']}.npz" for entry in entries]


def resolve_manifest_entry(spec: str) -> Path:
    """`DIR/manifest.json#ENTRY` -> the artifact listed as ENTRY (its path) in that manifest, checked."""
    manifest_path, name = spec.split("#", 1)
    manifest = load_manifest(manifest_path)
    entry = next((e for e in manifest.entries if e.raw["path"] == name), None)
    if entry is None:
        raise InputError(manifest.path, "artifacts", f"no entry {name!r}; entries: "
                                                     f"{', '.join(e.raw['path'] for e in manifest.entries)}")
    return manifest.verified(entry)


def spec_artifact(spec: str, mode: str | None) -> Path:
    """The artifact of a spec: a file; DIR (or DIR/manifest.json) -> its `mode` (default stream) fp32
    graph; DIR#PRECISION[/FORMAT] -> the one of that precision (and format: onnx, ort, coreml);
    DIR/manifest.json#ENTRY -> the entry listed at path ENTRY. Picked by reference_runtime.artifacts.card.resolve_artifact."""
    from reference_runtime.artifacts.card import ARTIFACT_FORMATS, resolve_artifact

    target, _, pick = spec.partition("#")
    if pick and any(e.raw["path"] == pick for e in load_manifest(target).entries):
        return resolve_manifest_entry(spec)
    precision, _, fmt = pick.partition("/")
    return resolve_artifact(target, mode, precision or None, fmt or None, tuple(ARTIFACT_FORMATS)).path


def open_spec(spec: str, mode: str | None, skeleton_path=None, lookahead: int | None = None):
    """`torch:CKPT` or an artifact spec (spec_artifact) -> a backend with step()/run(); `lookahead`:
    the torch backend's in incremental mode (an artifact has its own)."""
    if spec.startswith("torch:"):
        checkpoint = load_checkpoint(spec[len("torch:"):])
        return make_backend("torch", mode or "stream", checkpoint=checkpoint,
                            skeleton=resolve_skeleton_for(checkpoint, skeleton_path),
                            lookahead=lookahead if mode == INCREMENTAL else None)
    path = spec_artifact(spec, mode)
    return make_backend(ARTIFACT_BACKENDS[path.suffix], mode, artifact=path)


def _identity(runner) -> str | None:
    """What a runner runs, as bytes: its artifact's digest, or (the torch backend) its checkpoint's sha256."""
    if runner.path is not None:
        return "artifact " + artifact_digest(runner.path)[0]
    checkpoint = runner.card.raw.get("source_checkpoint_sha256")
    return None if checkpoint is None else "checkpoint " + checkpoint


def _check_budget_judgeable(spec_a: str, spec_b: str, runner_a, runner_b) -> None:
    """The budgets are B's drift from an fp32 reference: A must be one, and not B itself (against
    itself any artifact drifts by nothing)."""
    if getattr(runner_a, "precision", "fp32") != "fp32":
        raise InputError(spec_a, "A", f"measures {runner_a.precision}; budgets judge B against an fp32 reference")
    same = _identity(runner_a)
    if same is not None and same == _identity(runner_b):
        raise InputError(spec_b, "B", "is the same model as A; against itself anything meets a budget")


def compare(spec_a: str, spec_b: str, sequence_paths, mode: str | None = None, skeleton_path=None,
            progress=None, budgets: dict | None = None, section: str | None = None, budgets_path=None) -> dict:
    """Run A and B over every sequence from a reset; B's differences from A in tensors and pose space,
    judged against budgets[section] (default accuracy.<B's precision>) when budgets are given."""
    runner_b = open_spec(spec_b, mode, skeleton_path)
    mode = mode or runner_b.mode
    runner_a = open_spec(spec_a, mode, skeleton_path, lookahead=runner_b.lookahead)  # a torch A runs B's
    if runner_b.mode != runner_a.mode:
        raise InputError(None, "--mode", f"A runs mode {runner_a.mode!r} but B runs {runner_b.mode!r}; compare like with like")
    if runner_b.lookahead != runner_a.lookahead:  # rows of one would describe other frames than the other's
        raise InputError(spec_b, "model_card.lookahead", f"B looks {runner_b.lookahead} frames ahead but A "
                                                         f"{runner_a.lookahead}; compare like with like")
    sequences = [load_sequence(p) for p in sequence_paths]
    limits = None
    if budgets is not None:
        _check_budget_judgeable(spec_a, spec_b, runner_a, runner_b)
        expected = budget_name(runner_b.name, getattr(runner_b, "precision", "fp32"))
        if section is not None and section != expected:  # a looser section would pass a worse artifact
            raise InputError(budgets_path, "--budget-section", f"B measures {runner_b.precision}, judged by {expected}, not {section}")
        section = expected
        limits = budget_section(budgets, section, budgets_path)
    result = evaluate(runner_a, runner_b, sequences, limits, progress=progress)
    report = {
        "a": spec_a, "b": spec_b, "mode": runner_a.mode,
        "sequences": [s.name for s in sequences],
        "tensor": result.tensor,
        "overall": result.summary,
        "by_combo": result.by_combo,
        "by_kind": result.by_kind,
    }
    if limits is not None:
        report["budget"] = {"file": str(budgets_path), "section": section, "checks": [c.to_dict() for c in result.checks]}
    report["passed"] = result.passed is not False
    return report
