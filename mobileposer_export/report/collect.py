"""The numbers behind `mpx report`: which artifacts, their pose-space differences from the float
reference on golden sequences, the skeleton player's joint positions, and per-stage latency samples."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from reference_runtime.artifacts.manifest import load_manifest
from reference_runtime.comparator.budgets import budget_name, budget_section
from reference_runtime.comparator.comparison import global_positions
from reference_runtime.comparator.harness import ImuSequence, Recorded, evaluate
from reference_runtime.constants import COMBOS, FPS, JOINT_NAMES, SITES, site_mask
from reference_runtime.errors import InputError
from reference_runtime.io.files import load_npz, require_array
from reference_runtime.body.rotations import axis_angle_to_matrix, forward_kinematics
from reference_runtime.body.skeleton import Skeleton

from mobileposer_export.validation.compare import load_sequence

# 3, 3, 2 and 1 devices, every motion kind but one in the mix: enough to see where a precision breaks, fast
DEFAULT_SEQUENCES = ("walk_lw_rp_h", "jumping_jacks_lw_lp_h", "mixed_rw_rp", "squat_rp")
STAGES = ("frontend", "network", "translation", "physics", "total")


@dataclass
class Artifact:
    name: str
    path: Path
    precision: str
    mode: str
    bytes: int
    sha256: str
    ort_path: Path | None = None
    ort_bytes: int | None = None


@dataclass
class ReportSequence:
    seq: ImuSequence
    path: Path
    gt_pose: np.ndarray | None = None   # (T, 24, 3, 3) local rotations
    gt_tran: np.ndarray | None = None   # (T, 3)
    frame_kinds: np.ndarray = field(default_factory=lambda: np.array([]))


def select_artifacts(artifacts_dir: Path, mode: str) -> tuple[list[Artifact], list[str]]:
    """The ONNX artifacts of one mode in an export directory (every entry checked against the
    manifest), fp32 first; and the manifest entries left out, with why."""
    manifest = load_manifest(artifacts_dir)
    manifest.verify_all()
    ort = {(e.mode, e.precision): e for e in manifest.entries if e.format == "ort"}
    chosen, skipped = [], []
    for e in manifest.entries:
        rel = e.raw["path"]
        if e.format == "ort":
            continue
        if e.format != "onnx":
            skipped.append(f"{rel} ({e.format}: the report runs the ONNX artifacts)")
        elif e.mode != mode:
            skipped.append(f"{rel} (mode {e.mode}; the report compares mode {mode})")
        else:
            twin = ort.get((e.mode, e.precision))
            chosen.append(Artifact(f"onnx-{e.precision}-{e.mode}", e.path, e.precision, e.mode, e.bytes, e.sha256,
                                   twin.path if twin else None, twin.bytes if twin else None))
    if not any(a.precision == "fp32" for a in chosen):
        raise InputError(manifest.path, "artifacts", f"needs the {mode} fp32 .onnx artifact (the player's float model)")
    chosen.sort(key=lambda a: (a.precision != "fp32", a.precision))
    return chosen, skipped


def load_report_sequence(path, max_frames: int | None = None) -> ReportSequence:
    """A model-input sequence with, when present, its ground truth (gt_pose_aa, gt_tran) checked."""
    path = Path(path)
    seq = load_sequence(path)
    if len(seq.imu) == 0:
        raise InputError(path, "imu", "expected at least one frame, got 0")
    data = load_npz(path)
    frames = len(seq.imu)
    gt_pose = gt_tran = None
    if "gt_pose_aa" in data or "gt_tran" in data:
        aa = require_array(data, "gt_pose_aa", path, shape_tail=(len(JOINT_NAMES), 3), ndim=3)
        tran = require_array(data, "gt_tran", path, shape_tail=(3,), ndim=2)
        for key, arr in (("gt_pose_aa", aa), ("gt_tran", tran)):
            if len(arr) != frames:
                raise InputError(path, key, f"expected {frames} frames (as imu), got {len(arr)}")
        gt_pose = axis_angle_to_matrix(aa.astype(np.float64))
        gt_tran = tran.astype(np.float64)
    kinds = seq.frame_kinds if seq.frame_kinds is not None else np.array([seq.kind] * frames)
    if max_frames is not None and frames > max_frames:
        seq = ImuSequence(seq.name, seq.imu[:max_frames], seq.kind, seq.combo,
                          None if seq.frame_kinds is None else seq.frame_kinds[:max_frames], seq.source)
        kinds = kinds[:max_frames]
        gt_pose = None if gt_pose is None else gt_pose[:max_frames]
        gt_tran = None if gt_tran is None else gt_tran[:max_frames]
    return ReportSequence(seq, path, gt_pose, gt_tran, np.asarray(kinds).astype(str))


def default_sequence_paths(golden_dir: Path) -> list[Path]:
    paths = [golden_dir / "sequences" / f"{name}.npz" for name in DEFAULT_SEQUENCES]
    present = [p for p in paths if p.is_file()]
    if not present:
        raise InputError(golden_dir / "sequences", None, "none of the default golden sequences found; pass --sequences FILE.npz ...")
    return present


def player_combos(combo: str) -> list[str]:
    """The sequence's own device combination, then every trained combination using a subset of its devices."""
    own = set(COMBOS.get(combo, ()))
    subsets = sorted((name for name, sites in COMBOS.items() if own and set(sites) < own),
                     key=lambda name: (-len(COMBOS[name]), name))
    return [combo] + subsets


def _limits(budgets: dict, section: str, source) -> dict[str, float] | None:
    """The limits of `section`, or None where the budget file has no such section (the report then
    says so instead of failing)."""
    node = budgets
    for part in section.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return budget_section(budgets, section, source) if isinstance(node, dict) else None


def accuracy(reference, artifacts: list[Artifact], runners: dict, sequences: list[ReportSequence],
             skeleton: Skeleton, budgets: dict, budgets_path, progress=None,
             reference_name: str | None = None) -> tuple[dict, dict]:
    """Each artifact against the float reference on each sequence's own device combination, judged
    by the budget section of the precision its graph measures (not the manifest's claim); the artifact
    named reference_name (--reference onnx) is the reference itself and is not judged.

    Returns the per-artifact summaries (what `mpx compare` reports, plus budget checks) and the raw
    outputs per (sequence, artifact name | "reference") for the player and the time series.
    """
    outputs: dict = {}
    summaries = {}
    for a in artifacts:
        runner = runners[a.name]
        section = budget_name("onnx", runner.precision)
        limits = None if a.name == reference_name else _limits(budgets, section, budgets_path)
        result = evaluate(reference, runner, [rs.seq for rs in sequences], limits, skeleton=skeleton,
                          progress=(lambda items, name=a.name: progress(items, f"accuracy {name}")) if progress else None)
        reference = Recorded(result.outputs_a(), skeleton)  # the reference runs once for all artifacts
        for r in result.sequences:
            outputs[(r.sequence.name, "reference")] = r.outputs_a
            outputs[(r.sequence.name, a.name)] = r.outputs_b
        if a.name == reference_name:
            note = "the reference itself (--reference onnx): not judged against itself"
        else:
            note = "no such budget section"
        budget = ({"section": section, "checks": [c.to_dict() for c in result.checks], "passed": result.passed}
                  if limits is not None else {"section": section, "checks": [], "passed": None, "note": note})
        summaries[a.name] = {
            "overall": result.summary, "tensor": result.tensor, "by_combo": result.by_combo, "budget": budget,
            "per_frame_angle_deg": {r.sequence.name: r.per_frame_angle_deg for r in result.sequences},
        }
    return summaries, outputs


def _root_aligned(pose: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    _, pos = forward_kinematics(np.asarray(pose, np.float64), skeleton.rest_joints, skeleton.parents)
    return pos


def gt_errors(outputs: dict, names: list[str], rs: ReportSequence, skeleton: Skeleton) -> dict[str, np.ndarray]:
    """Per-frame MPJPE (cm, root-aligned) of each model against the ground truth of the frame it describes."""
    if rs.gt_pose is None:
        return {}
    result = {}
    for name in names:
        out = outputs[(rs.seq.name, name)]
        truth = _root_aligned(rs.gt_pose[out["frame_index"]], skeleton)
        result[name] = np.linalg.norm(_root_aligned(out["pose"], skeleton) - truth, axis=-1).mean(axis=1) * 100
    return result


def _model_world(out: dict, skeleton: Skeleton, start_xz: np.ndarray) -> np.ndarray:
    """World joints with the floor at y = 0 and the first frame's root at start_xz."""
    pos = global_positions(out["pose"], out["tran"], skeleton)
    pos[..., 1] -= skeleton.floor_y
    pos[..., [0, 2]] += start_xz - pos[0, 0, [0, 2]]
    return pos


def _millimetres(pos: np.ndarray) -> list[int]:
    return np.round(pos * 1000).astype(np.int32).reshape(-1).tolist()


def player_data(float_name: str, artifacts: list[Artifact], runners: dict, outputs: dict,
                sequences: list[ReportSequence], skeleton: Skeleton, progress=None) -> dict:
    """Joint positions (integer mm, flattened T x 24 x 3) per sequence, device combination and model.

    Row i of a model is the call fed frame i; the ground truth shown with it is the frame that call
    describes (frame_index), so the three figures move together. Extra combinations mask the
    sequence's own devices down to a trained subset and run again.
    """
    players = []
    work = [(rs, combo) for rs in sequences for combo in player_combos(rs.seq.combo)]
    results: dict = {}
    for rs, combo in (progress(work, "player") if progress else work):
        for a in artifacts:
            key = (rs.seq.name, a.name)
            if combo == rs.seq.combo and key in outputs:
                results[(rs.seq.name, combo, a.name)] = outputs[key]
            else:
                imu = (rs.seq.imu * site_mask(COMBOS[combo])).astype(np.float32)
                results[(rs.seq.name, combo, a.name)] = runners[a.name].run(imu)
    for rs in sequences:
        frame_index = results[(rs.seq.name, rs.seq.combo, float_name)]["frame_index"]
        entry = {"name": rs.seq.name, "combo": rs.seq.combo, "frames": int(len(frame_index)),
                 "kinds": rs.frame_kinds[frame_index].tolist(), "frame_index": frame_index.tolist(),
                 "combos": {}, "gt": None}
        start_xz = np.zeros(2)
        if rs.gt_pose is not None:
            gt = global_positions(rs.gt_pose, rs.gt_tran, skeleton)
            gt[..., 1] -= gt[..., 1].min()  # the truth's own floor: its lowest point over the sequence
            gt = gt[frame_index]
            start_xz = gt[0, 0, [0, 2]]
            entry["gt"] = _millimetres(gt)
        for combo in player_combos(rs.seq.combo):
            entry["combos"][combo] = {
                "sites": [SITES[i] for i in COMBOS.get(combo, ())],
                "models": {a.name: _millimetres(_model_world(results[(rs.seq.name, combo, a.name)], skeleton, start_xz))
                           for a in artifacts}}
        players.append(entry)
    return {"fps": FPS, "parents": list(skeleton.parents), "joint_names": list(JOINT_NAMES), "float": float_name,
            "models": [a.name for a in artifacts], "sequences": players}


def latency(artifacts: list[Artifact], frames: int, threads: int = 1, progress=None) -> dict:
    """Per-stage per-frame latency of each artifact in the torch-free runtime, without and with
    physics, all runners interleaved frame by frame on one input (the loop of `mpx bench`) so a busy
    machine slows them alike; the first WARMUP_FRAMES are not timed."""
    from reference_runtime.runner import Runner
    from reference_runtime.comparator.latency import interleaved_samples, runtime_stages

    from mobileposer_export.bench.latency import WARMUP_FRAMES, bench_sequence, latency_stats

    if frames < 1:
        raise InputError(None, "--frames", f"expected at least 1, got {frames}")
    imu = bench_sequence(frames + WARMUP_FRAMES)
    configs = []
    for a in artifacts:
        for physics in (False, True):
            runner = Runner(a.path, threads=threads, physics=physics)
            runner.reset()
            configs.append({"name": a.name + ("+physics" if physics else ""), "artifact": a.name, "physics": physics,
                            "runner": runner})
    started = time.perf_counter()
    samples = interleaved_samples(imu, {c["name"]: runtime_stages(c["runner"]) for c in configs}, WARMUP_FRAMES,
                                  (lambda rows: progress(rows, "latency")) if progress else None)
    result = {"frames": frames, "warmup_frames": WARMUP_FRAMES, "threads": threads,
              "seconds": time.perf_counter() - started, "configs": []}
    for c in configs:
        stages = {s: samples[c["name"]][s] for s in STAGES}
        result["configs"].append({"name": c["name"], "artifact": c["artifact"], "physics": c["physics"],
                                  "stages": {s: latency_stats(v) for s, v in stages.items()}, "samples": stages})
    return result


def lookahead_costs(checkpoint, skeleton: Skeleton, stream_fp32: Path, lookaheads, sequences: int, seconds: float,
                    frames: int, threads: int = 1, progress=None) -> dict:
    """Accuracy against ground truth per lookahead next to the latency it costs (issue 15): stream and
    incremental at each L through `mpx evaluate`'s held-out evaluation (validation.evaluation, its
    per-configuration accuracy and latency), and each one's fp32 ONNX step graph timed in the
    torch-free runtime, all interleaved as `mpx bench` does (the incremental graphs exported now)."""
    import tempfile

    from reference_runtime.comparator.latency import interleaved_samples, wall_clock
    from reference_runtime.constants import INCREMENTAL
    from reference_runtime.runner import Runner

    from mobileposer_export.bench.latency import WARMUP_FRAMES, bench_sequence, latency_stats
    from mobileposer_export.export.incremental_graph import export_incremental_onnx
    from mobileposer_export.validation.evaluation import config_label, evaluate

    model = checkpoint.build_model()
    evaluation = evaluate(model, ("stream", INCREMENTAL), sequences, seconds, lookaheads=tuple(lookaheads),
                          progress=(lambda items, what: progress(items, "lookahead accuracy")) if progress else None)
    with tempfile.TemporaryDirectory(prefix="mpx-report-") as tmp:
        runners = {"stream": Runner(stream_fp32, threads=threads)}
        for lookahead in lookaheads:
            path = export_incremental_onnx(model, skeleton, Path(tmp) / f"incremental_L{lookahead}_fp32.onnx",
                                           checkpoint.sha256 or "unknown", lookahead)
            runners[config_label(INCREMENTAL, lookahead)] = Runner(path, threads=threads)
        for runner in runners.values():
            runner.reset()
        imu = bench_sequence(frames + WARMUP_FRAMES)
        # the graph call alone: what each lookahead adds to the frame (the other stages are the same for all)
        samples = interleaved_samples(imu, {name: wall_clock(r.backend.step) for name, r in runners.items()},
                                      WARMUP_FRAMES, (lambda rows: progress(rows, "lookahead latency")) if progress else None)
    rows = []
    for label, latency in evaluation["latency"].items():
        groups = evaluation["modes"][label]
        runtime = latency_stats(samples[label]["total"])
        rows.append({"config": label, "mode": latency["mode"], "lookahead": latency["lookahead"],
                     "lookahead_ms": latency["lookahead_ms"], "onnx_fp32": runtime,
                     "delay_ms": latency["lookahead_ms"] + runtime["p50_ms"], "eager_compute_ms": latency["compute_ms"],
                     "multiply_adds": latency["multiply_adds"],
                     "accuracy": {n: {k: g[k] for k in ("mpjpe", "tran", "contact", "mpjpe_baseline", "tran_baseline")}
                                  for n, g in groups.items()}})
    return {"sequences": sequences, "seconds": seconds, "kinds": evaluation["kinds"], "seeds": evaluation["seeds"],
            "frames": frames, "threads": threads, "rows": rows}
