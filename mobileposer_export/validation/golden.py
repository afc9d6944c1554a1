"""Golden files: inputs, the float reference's expected outputs, budgets and a manifest of hashes.

`generate` rebuilds golden/sequences and golden/expected deterministically (same bytes on a re-run
on the same versions) from procedural motions and the demo checkpoint; `verify` runs an exported
artifact through the runtime on the golden sequences and checks it against the expected outputs and
golden/budgets.toml.
"""

from __future__ import annotations

import json
import platform
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reference_runtime.comparator.budgets import budget_name, budget_section, load_budgets
from reference_runtime.comparator.harness import Recorded, evaluate
from reference_runtime.constants import COMBOS, DEFAULT_LOOKAHEAD, INCREMENTAL, MODES, site_mask
from reference_runtime.errors import InputError
from reference_runtime.io.files import atomic_write, load_npz, save_npz_deterministic
from reference_runtime.body.rotations import matrix_to_axis_angle
from reference_runtime.body.skeleton import Skeleton, default_skeleton, skeleton_from_dict

from mobileposer_export.model.checkpoints import Checkpoint, file_sha256
from mobileposer_export.validation.compare import load_sequence
from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR, resolve_skeleton_for

MANIFEST_NAME = "MANIFEST.json"
GENERATE_COMMAND = "mpx golden generate"
BUDGETS_NAME = "budgets.toml"  # the one golden file a person writes; record_budgets records its edits
RECORD_BUDGETS_COMMAND = "mpx golden record-budgets"
SECONDS = 4.0  # 120 frames a sequence keeps golden/ lean and CI fast


@dataclass(frozen=True)
class GoldenSpec:
    kind: str
    combo: str
    seed: int  # from 5000 on: never used for training or calibration

    @property
    def name(self) -> str:
        return f"{self.kind}_{self.combo}"


# Every motion kind, and 1-, 2- and 3-device combinations.
SPECS: tuple[GoldenSpec, ...] = (
    GoldenSpec("walk", "lw_rp_h", 5001), GoldenSpec("run", "rp_h", 5002), GoldenSpec("jumping_jacks", "lw_lp_h", 5003),
    GoldenSpec("squat", "rp", 5004), GoldenSpec("lunge", "lw_rp", 5005), GoldenSpec("wave", "rw_rp_h", 5006),
    GoldenSpec("box", "lw_lp", 5007), GoldenSpec("reach", "rw_lp", 5008), GoldenSpec("sit_stand", "lp_h", 5009),
    GoldenSpec("idle", "lp", 5010), GoldenSpec("mixed", "rw_rp", 5011), GoldenSpec("walk", "rp", 5012),
)
# A procedural walk recorded by phone (right pocket), watch (left wrist) and earbuds (head) at their
# own rates and clocks, calibrated and resampled by the device front end.
RAW_SPEC = GoldenSpec("walk", "lw_rp_h", 5013)
RAW_NAME = "raw_walk_lw_rp_h"
RAW_RECORDING = "raw_walk_recording.npz"
PLAN_PATH = "plans/demo_stream_mixed.json"
# incremental: its torch reference at the default lookahead (4) only; its quantized artifacts are judged
# against it, not against the window modes (a different function: issue 15)
EXPECTED_CONFIGS = tuple((mode, False) for mode in MODES) + (("stream", True), (INCREMENTAL, False))
GOLDEN_LOOKAHEAD = DEFAULT_LOOKAHEAD


def expected_name(sequence: str, mode: str, physics: bool) -> str:
    return f"{sequence}_{mode}{'_physics' if physics else ''}.npz"


def _versions() -> dict:
    import numpy
    import onnxruntime
    import osqp
    import torch
    return {"python": platform.python_version(), "numpy": numpy.__version__, "torch": torch.__version__,
            "onnxruntime": onnxruntime.__version__, "osqp": getattr(osqp, "__version__", "unknown")}


def float_fingerprint() -> dict:
    """Where float results are reproducible to the bit: the CPU's vector units (reference_runtime.machine)
    and the kernel family torch dispatches to on it."""
    import torch

    from reference_runtime.machine import float_fingerprint as cpu_fingerprint

    return {**cpu_fingerprint(), "torch_cpu_capability": torch.backends.cpu.get_cpu_capability()}


def same_float_machine(manifest: dict) -> bool:
    """True when this machine and these versions are the ones the goldens were made with, so a
    regeneration must give the same bytes; elsewhere it agrees only within [regeneration]."""
    return manifest.get("made_on") == float_fingerprint() and manifest.get("versions") == _versions()


def regeneration_differences(regenerated: Path, committed: Path, tolerances: dict[str, float]) -> list[str]:
    """How a regenerated golden file departs from the committed one beyond the stated tolerances:
    keys, shapes and dtypes must match, integers and strings exactly, floats within the
    `<key>_abs_max` tolerance (or `float_abs_max` for keys without their own)."""
    new, old = load_npz(regenerated), load_npz(committed)
    if sorted(new) != sorted(old):
        return [f"keys {sorted(new)} != {sorted(old)}"]
    problems = []
    for key in sorted(new):
        a, b = new[key], old[key]
        if a.shape != b.shape or a.dtype != b.dtype:
            problems.append(f"{key}: {a.dtype}{a.shape} != {b.dtype}{b.shape}")
        elif not np.issubdtype(a.dtype, np.floating):
            if not np.array_equal(a, b):
                problems.append(f"{key}: {int(np.sum(a != b))} values differ")
        else:
            limit = tolerances.get(f"{key}_abs_max", tolerances["float_abs_max"])
            worst = float(np.max(np.abs(a.astype(np.float64) - b), initial=0.0))
            if not worst <= limit:
                problems.append(f"{key}: max |difference| {worst:.3g} > {limit:g}")
    return problems


def make_sequence(spec: GoldenSpec) -> dict[str, np.ndarray]:
    """Model input and ground truth of one golden sequence."""
    from mobileposer_export.synth.imu import synthesize
    from mobileposer_export.synth.motion import generate

    motion = generate(spec.kind, SECONDS, spec.seed)
    frames = int(round(SECONDS * 30))
    synth = synthesize(motion.pose[:frames], motion.tran[:frames], motion.skeleton)
    imu = (synth["imu"] * site_mask(COMBOS[spec.combo])).astype(np.float32)
    kinds = np.asarray(motion.kinds[:frames] if len(motion.kinds) >= frames else [spec.kind] * frames).astype(str)
    return {"imu": imu, "kind": kinds, "combo": np.array(spec.combo), "seed": np.array(spec.seed),
            "gt_pose_aa": matrix_to_axis_angle(synth["pose"]).astype(np.float32),
            "gt_tran": synth["tran"], "gt_contact": synth["contact"].astype(np.uint8)}


def make_raw_sequence(out_dir: Path) -> dict[str, np.ndarray]:
    """The raw recording (written to sequences/) and the model input the front end makes of it."""
    import tempfile

    from reference_runtime.frontend.recording import calibrate, load_recording, to_model_input

    from mobileposer_export.synth.devices import record_devices
    from mobileposer_export.synth.imu import synthesize
    from mobileposer_export.synth.motion import generate

    motion = generate(RAW_SPEC.kind, SECONDS, RAW_SPEC.seed)
    frames = int(round(SECONDS * 30))
    recording = record_devices(motion, seed=RAW_SPEC.seed)
    with tempfile.TemporaryDirectory() as tmp:
        raw_path = recording.save(Path(tmp) / RAW_RECORDING)
        save_npz_deterministic(out_dir / "sequences" / RAW_RECORDING, load_npz(raw_path))
    loaded = load_recording(out_dir / "sequences" / RAW_RECORDING)
    imu = to_model_input(loaded, calibrate(loaded), recording.motion_times()).imu[:frames]
    synth = synthesize(motion.pose[:frames], motion.tran[:frames], motion.skeleton)
    return {"imu": imu.astype(np.float32), "kind": np.array([RAW_SPEC.kind] * frames), "combo": np.array(RAW_SPEC.combo),
            "seed": np.array(RAW_SPEC.seed), "recording": np.array(RAW_RECORDING),
            "gt_pose_aa": matrix_to_axis_angle(synth["pose"]).astype(np.float32),
            "gt_tran": synth["tran"], "gt_contact": synth["contact"].astype(np.uint8)}


def reference_outputs(checkpoint: Checkpoint, skeleton, imu: np.ndarray, mode: str, physics: bool) -> dict:
    from reference_runtime.backends.results import OUTPUT_KEYS
    from reference_runtime.stream import StreamRunner

    from mobileposer_export.model.torch_backend import TorchReference

    lookahead = GOLDEN_LOOKAHEAD if mode == INCREMENTAL else None
    out = StreamRunner(TorchReference(checkpoint.build_model(), skeleton, mode, lookahead), physics=physics).run(imu)
    return {key: out[key] for key in OUTPUT_KEYS}


def sequence_names() -> list[str]:
    return [s.name for s in SPECS] + [RAW_NAME]


def write_files(out_dir: Path, checkpoint: Checkpoint, names=None, progress=None,
                configs=EXPECTED_CONFIGS) -> list[Path]:
    """Write the sequences and the expected outputs of `configs` of `names` (default: all) under out_dir."""
    skeleton = resolve_skeleton_for(checkpoint)
    names = list(names or sequence_names())
    specs = {s.name: s for s in SPECS}
    work = [(name, cfg) for name in names for cfg in [None, *configs]]
    written = []
    imu: dict[str, np.ndarray] = {}
    for name, cfg in (progress(work) if progress else work):
        if cfg is None:
            data = make_raw_sequence(out_dir) if name == RAW_NAME else make_sequence(specs[name])
            imu[name] = data["imu"]
            written.append(save_npz_deterministic(out_dir / "sequences" / f"{name}.npz", data))
            if name == RAW_NAME:
                written.append(out_dir / "sequences" / RAW_RECORDING)
        else:
            mode, physics = cfg
            outputs = reference_outputs(checkpoint, skeleton, imu[name], mode, physics)
            written.append(save_npz_deterministic(out_dir / "expected" / expected_name(name, mode, physics), outputs))
    return written


def write_plan(out_dir: Path, checkpoint: Checkpoint, progress=None) -> Path:
    """The automatic precision plan of the checkpoint's stream graph, within budget accuracy.mixed."""
    import tempfile

    from reference_runtime.artifacts.config import plan_bytes

    from mobileposer_export.export.pipeline import export_artifacts
    from mobileposer_export.quantize.auto_plan import build_auto_plan
    from mobileposer_export.quantize.calibration import procedural_sequences

    budgets_path = out_dir / BUDGETS_NAME
    limits = budget_section(load_budgets(budgets_path), "accuracy.mixed", budgets_path)
    with tempfile.TemporaryDirectory() as tmp:
        export_artifacts(checkpoint, resolve_skeleton_for(checkpoint), Path(tmp) / "x", modes=("stream",),
                         formats=("onnx",), progress=False)
        plan, _ = build_auto_plan(Path(tmp) / "x" / "stream_fp32.onnx", procedural_sequences(), limits,
                                  progress=(lambda items, label: progress(items)) if progress else (lambda i, label: i))
    path = out_dir / PLAN_PATH
    atomic_write(path, lambda tmp_path: tmp_path.write_bytes(plan_bytes(plan)))
    return path


def generated_files() -> list[str]:
    """The files (relative to the golden directory) that generate writes."""
    names = sequence_names()
    return ([f"sequences/{name}.npz" for name in names] + [f"sequences/{RAW_RECORDING}"]
            + [f"expected/{expected_name(name, mode, physics)}" for name in names for mode, physics in EXPECTED_CONFIGS]
            + [PLAN_PATH, MANIFEST_NAME])


def check_generate_out(out_dir: Path) -> None:
    """Before any work: the hand-written budgets.toml the plan is searched within reads, and every file
    generate would write that exists already is one its MANIFEST.json lists (an earlier generate wrote it)."""
    out_dir = Path(out_dir)
    check_budgets_file(out_dir / BUDGETS_NAME)
    present = [rel for rel in generated_files() if (out_dir / rel).exists()]
    if not present:
        return
    listed = read_manifest(out_dir / MANIFEST_NAME)["files"] if (out_dir / MANIFEST_NAME).exists() else {}
    for rel in present:
        if rel != MANIFEST_NAME and rel not in listed:
            raise InputError(out_dir / rel, None, f"exists and is not a golden file {MANIFEST_NAME} lists; "
                                                  "refusing to overwrite it")


def check_budgets_file(path: Path) -> dict:
    """budgets.toml, every accuracy section one a verdict can judge by (accuracy.mixed among them: the
    automatic plan is searched within it)."""
    budgets = load_budgets(path)
    for section in dict.fromkeys(["mixed", *budgets.get("accuracy", {})]):
        budget_section(budgets, f"accuracy.{section}", path)
    return budgets


def generate(out_dir: Path = GOLDEN_DIR, checkpoint_path: Path = DEMO_CHECKPOINT, progress=None) -> dict:
    """Rebuild sequences/, expected/, the mixed-precision plan and MANIFEST.json under out_dir."""
    check_generate_out(out_dir)
    from mobileposer_export.model.checkpoints import load_checkpoint

    checkpoint = load_checkpoint(checkpoint_path)
    out_dir = Path(out_dir)
    files = sorted(write_files(out_dir, checkpoint, progress=progress))
    files.append(write_plan(out_dir, checkpoint, progress))
    files.append(out_dir / BUDGETS_NAME)
    return write_manifest(out_dir, checkpoint_path, checkpoint, files)


def write_manifest(out_dir: Path, checkpoint_path: Path, checkpoint: Checkpoint, files, names=None,
                   configs=EXPECTED_CONFIGS) -> dict:
    """MANIFEST.json over `files`: the sequences `names` (default all) and the expected `configs`."""
    names = set(names or sequence_names())
    sequences = [{"name": s.name, "kind": s.kind, "combo": s.combo, "seed": s.seed, "frames": int(SECONDS * 30)}
                 for s in SPECS if s.name in names]
    if RAW_NAME in names:
        sequences.append({"name": RAW_NAME, "kind": RAW_SPEC.kind, "combo": RAW_SPEC.combo, "seed": RAW_SPEC.seed,
                          "frames": int(SECONDS * 30), "recording": RAW_RECORDING})
    manifest = {
        "generator": GENERATE_COMMAND,
        "checkpoint": {"path": _relative(checkpoint_path, out_dir.parent), "sha256": checkpoint.sha256},
        "skeleton": resolve_skeleton_for(checkpoint).to_dict(),
        "versions": _versions(),
        "made_on": float_fingerprint(),
        "sequences": sequences,
        "expected": [{"mode": m, "physics": p} for m, p in configs],
        "files": {_relative(p, out_dir): file_sha256(p) for p in files},
    }
    atomic_write(out_dir / MANIFEST_NAME, lambda tmp: tmp.write_text(json.dumps(manifest, indent=1) + "\n"))
    return manifest


def record_budgets(golden_dir: Path = GOLDEN_DIR) -> dict:
    """MANIFEST.json with the hash of an edited budgets.toml, the one golden file a person writes: every
    generated file must still match its hash (a rebuild elsewhere would move them by float rounding),
    every accuracy section must be one verify can judge by, and the manifest keeps its provenance."""
    path = Path(golden_dir) / MANIFEST_NAME
    manifest = read_manifest(path)
    budgets_path = listed_file(manifest, golden_dir, BUDGETS_NAME)
    _check_listed_hashes(manifest, golden_dir, path, skip=BUDGETS_NAME)
    check_budgets_file(budgets_path)
    manifest["files"][BUDGETS_NAME] = file_sha256(budgets_path)
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(manifest, indent=1) + "\n"))
    return manifest


def _relative(path: Path, root: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(Path(root).resolve()))
    except ValueError:
        return str(path)


def _check_manifest_fields(manifest, path: Path) -> None:
    """The fields verify reads, with their types (a list where an object belongs raised a traceback)."""
    def need(ok: bool, field: str | None, expected: str) -> None:
        if not ok:
            raise InputError(path, field, f"expected {expected}")

    need(isinstance(manifest, dict), None, "a JSON object")
    files = manifest.get("files")
    need(isinstance(files, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()),
         "files", "an object mapping each golden file's relative path to its sha256")
    checkpoint = manifest.get("checkpoint")
    need(isinstance(checkpoint, dict) and all(isinstance(checkpoint.get(k), str) for k in ("path", "sha256")),
         "checkpoint", "an object with the checkpoint's path and sha256")
    sequences = manifest.get("sequences")
    need(isinstance(sequences, list) and sequences and all(isinstance(q, dict) and isinstance(q.get("name"), str)
                                                           for q in sequences),
         "sequences", "a non-empty list of objects, each with a name")
    skeleton = manifest.get("skeleton")
    need(isinstance(skeleton, (str, dict)), "skeleton", "the skeleton the goldens were made with (its joints, or a built-in one's name)")
    expected = manifest.get("expected")
    need(isinstance(expected, list) and all(isinstance(e, dict) and isinstance(e.get("mode"), str)
                                            and isinstance(e.get("physics"), bool) for e in expected),
         "expected", "a list of objects, each with a mode and physics true or false")
    # verify judges every listed sequence by default: a list shorter than the files hashed narrowed it
    hashed = {rel[len("sequences/"):-len(".npz")] for rel in files if rel.startswith("sequences/") and rel.endswith(".npz")}
    named = {q["name"] for q in sequences} | {Path(q["recording"]).stem for q in sequences if isinstance(q.get("recording"), str)}
    need(hashed == named, "sequences", f"every golden sequence file listed in files, and no other (files hash "
                                       f"{', '.join(sorted(hashed - named)) or 'none'} beyond the list; the list names "
                                       f"{', '.join(sorted(named - hashed)) or 'none'} beyond the files)")


def golden_skeleton(manifest: dict, golden_dir: Path) -> Skeleton:
    """The skeleton the goldens were made with: recorded whole, or (goldens written before it was)
    named, which only the built-in one can be."""
    path = Path(golden_dir) / MANIFEST_NAME
    recorded = manifest["skeleton"]
    if isinstance(recorded, dict):
        return skeleton_from_dict(recorded, f"{path}: skeleton")
    if recorded == default_skeleton().name:
        return default_skeleton()
    raise InputError(path, "skeleton", f"names {recorded!r} without its joints, and only the built-in "
                                       f"{default_skeleton().name!r} is known by name; regenerate with `{GENERATE_COMMAND}`")


def listed_file(manifest: dict, golden_dir: Path, rel: str) -> Path:
    """A golden file verify reads: only one the manifest lists, so check_manifest has hashed it (an
    edited budgets.toml dropped from the list loosened the verdict unnoticed)."""
    if rel not in manifest["files"]:
        raise InputError(Path(golden_dir) / MANIFEST_NAME, "files",
                         f"does not list {rel}, which verify reads: every golden input must be listed with its sha256")
    return Path(golden_dir) / rel


def read_manifest(path: Path) -> dict:
    """MANIFEST.json, its fields typed (not yet its files' hashes)."""
    try:
        manifest = json.loads(path.read_text())
    except OSError:
        raise InputError(path, None, f"no golden manifest; run `{GENERATE_COMMAND}`") from None
    except json.JSONDecodeError as exc:
        raise InputError(path, None, f"not valid JSON ({exc.msg})") from None
    _check_manifest_fields(manifest, path)
    return manifest


def _check_listed_hashes(manifest: dict, golden_dir: Path, path: Path, skip: str | None = None) -> None:
    stale = []
    root = Path(golden_dir).resolve()
    for rel, sha in manifest["files"].items():
        file = Path(golden_dir) / rel
        if not file.resolve().is_relative_to(root):
            raise InputError(path, f"files.{rel}", "leads outside the golden directory")
        if rel == skip:
            continue
        if not file.is_file():
            stale.append(f"{rel} (missing)")
        elif file_sha256(file) != sha:
            stale.append(f"{rel} (sha256 differs)")
    if stale:
        edited = f" (an edit of {BUDGETS_NAME} alone: `{RECORD_BUDGETS_COMMAND}`)" if f"{BUDGETS_NAME} (sha256 differs)" in stale else ""
        raise InputError(path, "files", f"stale golden files: {', '.join(stale[:5])}"
                                        f"{' ...' if len(stale) > 5 else ''}; regenerate with `{GENERATE_COMMAND}`{edited}")


def check_manifest(golden_dir: Path = GOLDEN_DIR) -> dict:
    """The manifest, after checking every listed file's hash; stale or edited goldens are an error."""
    path = Path(golden_dir) / MANIFEST_NAME
    manifest = read_manifest(path)
    _check_listed_hashes(manifest, golden_dir, path)
    return manifest


def verify_artifact(path: Path, golden_dir: Path = GOLDEN_DIR, sequences: list[str] | None = None,
                    physics: bool = False, manifest: dict | None = None, mode: str | None = None) -> dict:
    """Run one artifact over the golden sequences; every budget of its precision with its measured value.
    mode: the mode asked for (--mode), which the artifact's card must have."""
    from mobileposer_export.backends import backend_for_artifact, make_backend

    manifest = manifest or check_manifest(golden_dir)
    backend_kind = backend_for_artifact(path)
    backend = make_backend(backend_kind, mode, artifact=path, physics=physics)
    card_sha = backend.card.raw.get("source_checkpoint_sha256")
    if card_sha != manifest["checkpoint"]["sha256"]:  # a card without it skipped this check
        exported = f"exported from checkpoint {card_sha[:12]}…" if isinstance(card_sha, str) and card_sha else "names no checkpoint"
        raise InputError(path, "model_card.source_checkpoint_sha256",
                         f"{exported}, but the goldens are of {manifest['checkpoint']['sha256'][:12]}… "
                         f"({manifest['checkpoint']['path']})")
    if backend.mode == INCREMENTAL and backend.lookahead != GOLDEN_LOOKAHEAD:
        raise InputError(path, "model_card.lookahead",
                         f"is {backend.lookahead}; the goldens exist for lookahead {GOLDEN_LOOKAHEAD} only "
                         f"(export with --lookahead {GOLDEN_LOOKAHEAD} to verify)")
    if {"mode": backend.mode, "physics": physics} not in manifest.get("expected", []):
        raise InputError(Path(golden_dir) / MANIFEST_NAME, "expected",
                         f"holds no expected outputs for mode {backend.mode}{' with physics' if physics else ''}; "
                         f"regenerate the goldens with `{GENERATE_COMMAND}`")
    names = sequences or [s["name"] for s in manifest["sequences"]]
    known = {s["name"] for s in manifest["sequences"]}
    unknown = sorted(set(names) - known)
    if unknown:
        raise InputError(None, "--sequences", f"no golden sequence {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    expected_paths = {name: listed_file(manifest, golden_dir, f"expected/{expected_name(name, backend.mode, physics)}")
                      for name in names}
    sequence_paths = [listed_file(manifest, golden_dir, f"sequences/{name}.npz") for name in names]

    def expected(seq) -> dict:
        return load_npz(expected_paths[seq.name])

    section = budget_name(backend_kind, backend.precision) + ("-physics" if physics else "")  # measured, not the card's
    budgets_path = listed_file(manifest, golden_dir, BUDGETS_NAME)
    result = evaluate(Recorded(expected, golden_skeleton(manifest, golden_dir), Path(golden_dir) / MANIFEST_NAME), backend, [load_sequence(p) for p in sequence_paths],
                      budget_section(load_budgets(budgets_path), section, budgets_path))
    return {"artifact": str(path), "backend": backend_kind, "precision": backend.precision, "mode": backend.mode,
            "lookahead": backend.lookahead if backend.mode == INCREMENTAL else None, "physics": physics, "sequences": names, "budget_section": section,
            "checks": [c.to_dict() for c in result.checks], "passed": result.passed,
            "tensor": result.tensor}


def artifacts_in(target: Path) -> list[Path]:
    """An artifact itself, or every artifact listed in an export directory's manifest; whatever a
    manifest lists is checked against it first (sha256, bytes, inside the directory)."""
    from reference_runtime.artifacts.manifest import load_manifest, verify_listed

    target = Path(target)
    if target.is_dir() and target.suffix != ".mlpackage":
        manifest = load_manifest(target)
        return [manifest.verified(entry) for entry in manifest.entries]
    if not target.exists():
        raise InputError(target, None, "artifact not found")
    return [verify_listed(target)]
