"""Compare two backends (float vs quantized, torch vs exported) over IMU sequences, in pose space."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reference_runtime.comparator.comparison import pose_differences, summarize, tensor_errors
from reference_runtime.constants import COMBOS, IMU_DIM, N_SITES
from reference_runtime.errors import InputError
from reference_runtime.artifacts.manifest import load_manifest
from reference_runtime.io.files import load_npz, require_array

from mobileposer_export.backends import make_backend
from mobileposer_export.defaults import GOLDEN_DIR, resolve_skeleton_for
from mobileposer_export.model.checkpoints import load_checkpoint

ARTIFACT_BACKENDS = {".onnx": "onnx", ".ort": "onnx", ".mlpackage": "coreml"}


@dataclass
class Sequence:
    name: str
    imu: np.ndarray
    kind: str
    combo: str
    frame_kinds: np.ndarray | None = None


def combo_of(imu: np.ndarray) -> str:
    """Name of the device combination whose sites carry data (a list when it is not a trained combo)."""
    present = tuple(i for i in range(N_SITES)
                    if np.any(imu[:, 3 * i:3 * i + 3]) or np.any(imu[:, 15 + 9 * i:15 + 9 * i + 9]))
    for name, sites in COMBOS.items():
        if sites == present:
            return name
    return "sites" + "".join(map(str, present))


def load_sequence(path) -> Sequence:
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
    combo = str(np.asarray(data["combo"]).reshape(-1)[0]) if "combo" in data else combo_of(imu)
    return Sequence(path.stem, imu, kind, combo, frame_kinds)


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
    DIR/manifest.json#ENTRY -> the entry listed at path ENTRY. Picked by runner.resolve_artifact."""
    from reference_runtime.runner import ARTIFACT_FORMATS, resolve_artifact

    target, _, pick = spec.partition("#")
    if pick and any(e.raw["path"] == pick for e in load_manifest(target).entries):
        return resolve_manifest_entry(spec)
    precision, _, fmt = pick.partition("/")
    return resolve_artifact(target, mode, precision or None, fmt or None, tuple(ARTIFACT_FORMATS)).path


def open_spec(spec: str, mode: str | None, skeleton_path=None):
    """`torch:CKPT` or an artifact spec (spec_artifact) -> a backend with step()/run()."""
    if spec.startswith("torch:"):
        checkpoint = load_checkpoint(spec[len("torch:"):])
        return make_backend("torch", mode or "stream", checkpoint=checkpoint,
                            skeleton=resolve_skeleton_for(checkpoint, skeleton_path))
    path = spec_artifact(spec, mode)
    return make_backend(ARTIFACT_BACKENDS[path.suffix], mode, artifact=path)


def compare(spec_a: str, spec_b: str, sequence_paths, mode: str | None = None, skeleton_path=None,
            progress=None) -> dict:
    """Run A and B over every sequence from a reset; B's differences from A in tensors and pose space."""
    runner_b = open_spec(spec_b, mode, skeleton_path)
    mode = mode or getattr(runner_b, "mode", None)
    runner_a = open_spec(spec_a, mode or getattr(runner_b, "mode", None), skeleton_path)
    if runner_b.mode != runner_a.mode:
        raise InputError(None, "--mode", f"A runs mode {runner_a.mode!r} but B runs {runner_b.mode!r}; compare like with like")
    skeleton = runner_a.skeleton
    sequences = [load_sequence(p) for p in sequence_paths]
    outputs_a, outputs_b, diffs, labels = [], [], [], []
    for seq in (progress(sequences) if progress else sequences):
        out_a, out_b = runner_a.run(seq.imu), runner_b.run(seq.imu)
        outputs_a.append(out_a)
        outputs_b.append(out_b)
        diffs.append(pose_differences(out_a, out_b, skeleton))
        kinds = seq.frame_kinds[out_a["frame_index"]] if seq.frame_kinds is not None else [seq.kind] * len(seq.imu)
        labels.append(np.array([f"{seq.name}:{i} ({k})" for i, k in zip(out_a["frame_index"], kinds)]))
    concat = {k: np.concatenate([o[k] for o in outputs_a]) for k in ("pose", "joints", "tran", "contact_logits")}
    concat_b = {k: np.concatenate([o[k] for o in outputs_b]) for k in ("pose", "joints", "tran", "contact_logits")}
    report = {
        "a": spec_a, "b": spec_b, "mode": runner_a.mode,
        "sequences": [s.name for s in sequences],
        "tensor": tensor_errors(concat, concat_b),
        "overall": summarize(diffs, frame_labels=labels),
    }
    for group in ("combo", "kind"):
        names = sorted({getattr(s, group) for s in sequences})
        report[f"by_{group}"] = {
            name: _brief(summarize([d for d, s in zip(diffs, sequences) if getattr(s, group) == name]))
            for name in names
        }
    return report


def _brief(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in ("per_joint", "worst_frames")}
