"""`mpx report`: export (or reuse) artifacts, compare, bench, and write one self-contained report.html."""

from __future__ import annotations

import json
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from reference_runtime.comparator.budgets import budget_section, check_budgets, load_budgets
from reference_runtime.comparator.harness import MIN_VERDICT_FRAMES, check_judgeable
from reference_runtime.comparator.latency import p99_within
from reference_runtime.errors import InputError
from reference_runtime.io.files import atomic_write

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR, resolve_checkpoint, resolve_skeleton_for
from mobileposer_export.progress import frame_progress
from mobileposer_export.report import collect
from mobileposer_export.report.page import render

REPORT_NAME = "report.html"
DATA_NAME = "report.json"
DEMO_PLAN = GOLDEN_DIR / "plans" / "demo_stream_mixed.json"
DEFAULT_PRECISIONS = ("fp32", "int8")
DEFAULT_LOOKAHEADS = (0, 1, 2, 3, 4)


def _frame_budget_ms(budgets: dict, budgets_path) -> float:
    """latency.frame.hz60_ms: the frame budget the report's rows are held to (default 1000 / 60)."""
    from mobileposer_export.bench.latency import FRAME_BUDGET_MS

    value = budgets.get("latency", {}).get("frame", {}).get("hz60_ms", FRAME_BUDGET_MS)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value <= 1000:
        raise InputError(budgets_path, "latency.frame.hz60_ms", f"expected milliseconds in (0, 1000], got {value!r}")
    return float(value)


def _latency_summary(lat: dict, name: str, frames: int, frame_budget_ms: float, budgets: dict, budgets_path) -> dict:
    """The latency verdicts of one artifact; none on p99s of too few frames (p99_within)."""
    plain = next(c for c in lat["configs"] if c["artifact"] == name and not c["physics"])
    physics = next(c for c in lat["configs"] if c["artifact"] == name and c["physics"])
    limits = budget_section(budgets, "latency.stages", budgets_path) if "stages" in budgets.get("latency", {}) else {}
    measured = {"physics_p99_ms": physics["stages"]["physics"]["p99_ms"],
                "total_with_physics_p99_ms": physics["stages"]["total"]["p99_ms"]}
    within = p99_within(frames, plain["stages"]["total"]["p99_ms"], frame_budget_ms)
    checks = [c.to_dict() for c in check_budgets(limits, measured)] if within is not None else []  # same p99 rule
    return {"total": plain["stages"]["total"], "total_physics": physics["stages"]["total"],
            "within_frame_budget": within,
            "budget": {"section": "latency.stages", "checks": checks,
                       "passed": all(c["passed"] for c in checks) if checks else None}}


def _check_own_export(out_dir: Path) -> None:
    """OUT/artifacts is replaced (only what that export wrote) when an earlier report in OUT exported it;
    anything else there is the user's: a report once deleted an export copied to OUT/artifacts."""
    artifacts = out_dir / "artifacts"
    if not artifacts.exists() or (artifacts.is_dir() and not any(artifacts.iterdir())):
        return
    from reference_runtime.io.files import read_json

    earlier = out_dir / DATA_NAME
    try:
        recorded = read_json(earlier, "report").get("artifacts_dir") if earlier.is_file() else None
    except (InputError, AttributeError):
        recorded = None
    own = isinstance(recorded, str) and Path(recorded).resolve() == artifacts.resolve()
    if not own:
        raise InputError(artifacts, None, "holds files no earlier report in this --out exported; pass --artifacts "
                                          f"{artifacts} to report on them, or choose another --out")


def build_report(checkpoint_path=None, out_dir="report", artifacts_dir=None, sequence_paths=None, frames: int = 150,
                 sequence_frames: int | None = None, precisions=DEFAULT_PRECISIONS, plan_path=None, mode: str = "stream",
                 reference: str = "torch", budgets_path=None, skeleton_path=None, threads: int = 1,
                 progress: bool = True, lookaheads=DEFAULT_LOOKAHEADS, eval_sequences: int = 1,
                 eval_seconds: float = 8.0) -> dict:
    """Everything the page shows, as a JSON-ready dict; writes OUT/report.html and OUT/report.json.
    `lookaheads` (stream mode; empty for none): the incremental mode at each L against stream, accuracy
    against ground truth on `eval_sequences` held-out sequences of `eval_seconds` per device count."""
    import torch

    from mobileposer_export.backends import make_backend
    from mobileposer_export.bench.latency import machine_info
    from mobileposer_export.export.inspection import inspect_artifact

    started = time.perf_counter()
    seconds: dict[str, float] = {}
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(out_dir, None, "exists and is not a directory")
    for name in (REPORT_NAME, DATA_NAME):  # checked before the work, not when it is written
        if (out_dir / name).exists() and not (out_dir / name).is_file():
            raise InputError(out_dir / name, "--out", "exists and is not a file; the report writes it")
    if reference not in ("torch", "onnx"):
        raise InputError(None, "--reference", f"expected torch or onnx, got {reference!r}")
    if frames < 1:
        raise InputError(None, "--frames", f"expected at least 1, got {frames}")
    if lookaheads and mode != "stream":
        raise InputError(None, "--lookahead", f"the lookahead table compares incremental with stream; the report's mode is {mode}")
    if eval_sequences < 1 or eval_seconds < 3.0:
        raise InputError(None, "--eval-sequences" if eval_sequences < 1 else "--eval-seconds",
                         f"expected at least 1 sequence of at least 3 s, got {eval_sequences} of {eval_seconds} s")
    if sequence_frames is not None and sequence_frames < MIN_VERDICT_FRAMES:
        raise InputError(None, "--sequence-frames", f"expected at least {MIN_VERDICT_FRAMES} (1 s: the report's verdicts "
                                                    f"need it), got {sequence_frames}")
    budgets_path = Path(budgets_path) if budgets_path is not None else GOLDEN_DIR / "budgets.toml"
    budgets = load_budgets(budgets_path)
    frame_budget_ms = _frame_budget_ms(budgets, budgets_path)
    # every input is read and checked before anything is written
    checkpoint = resolve_checkpoint(checkpoint_path)
    skeleton = resolve_skeleton_for(checkpoint, skeleton_path)
    paths = list(sequence_paths) if sequence_paths else collect.default_sequence_paths(GOLDEN_DIR)
    sequences = [collect.load_report_sequence(p, sequence_frames) for p in paths]
    check_judgeable([rs.seq for rs in sequences])
    if artifacts_dir is None:
        _check_own_export(out_dir)
    torch.set_num_threads(threads)
    progress_fn = (lambda items, what: frame_progress(items, what)) if progress else None

    t0 = time.perf_counter()
    if artifacts_dir is None:
        from mobileposer_export.export.pipeline import export_artifacts
        is_demo = checkpoint_path is None or Path(checkpoint_path).resolve() == DEMO_CHECKPOINT.resolve()
        plan = plan_path if plan_path is not None else (DEMO_PLAN if is_demo and DEMO_PLAN.is_file() else None)
        wanted = list(precisions) + (["mixed"] if plan is not None and "mixed" not in precisions else [])
        if "mixed" in wanted and plan is None:
            raise InputError(None, "--plan", "precision mixed needs --plan PLAN.json for this checkpoint")
        artifacts_dir = out_dir / "artifacts"
        # a report run again replaces its own earlier export (only the files that export wrote)
        export_artifacts(checkpoint, skeleton, artifacts_dir, modes=(mode,), formats=("onnx",), precisions=tuple(wanted),
                         progress=progress, plan_path=plan, force=True)
    artifacts, skipped = collect.select_artifacts(Path(artifacts_dir), mode)
    seconds["export"] = time.perf_counter() - t0

    runners = {}
    for a in artifacts:
        runner = make_backend("onnx", mode, artifact=a.path, skeleton=skeleton)
        card_sha = runner.card.raw.get("source_checkpoint_sha256")
        if checkpoint.sha256 and card_sha not in (None, "unknown", checkpoint.sha256):
            raise InputError(a.path, "model_card.source_checkpoint_sha256",
                             f"exported from checkpoint {card_sha[:12]}…, not {checkpoint.path} ({checkpoint.sha256[:12]}…)")
        runners[a.name] = runner
    float_name = artifacts[0].name
    ref = (make_backend("torch", mode, checkpoint=checkpoint, skeleton=skeleton) if reference == "torch"
           else runners[float_name])

    t0 = time.perf_counter()
    summaries, outputs = collect.accuracy(ref, artifacts, runners, sequences, skeleton, budgets, budgets_path, progress_fn,
                                          reference_name=None if reference == "torch" else float_name)
    seconds["accuracy"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    player = collect.player_data(float_name, artifacts, runners, outputs, sequences, skeleton, progress_fn)
    seconds["player"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    lat = collect.latency(artifacts, frames, threads, progress_fn)
    lat["stages"] = list(collect.STAGES)
    seconds["latency"] = time.perf_counter() - t0
    lookahead_table = None
    if lookaheads:
        t0 = time.perf_counter()
        lookahead_table = collect.lookahead_costs(checkpoint, skeleton, artifacts[0].path, lookaheads, eval_sequences,
                                                  eval_seconds, frames, threads, progress_fn)
        seconds["lookahead"] = time.perf_counter() - t0

    time_series = {}
    for rs in sequences:
        frame_index = outputs[(rs.seq.name, "reference")]["frame_index"]
        names = [a.name for a in artifacts]
        time_series[rs.seq.name] = {
            "combo": rs.seq.combo, "kinds": rs.frame_kinds[frame_index].tolist(),
            "angle_deg": {n: summaries[n]["per_frame_angle_deg"][rs.seq.name].tolist() for n in names},
            "gt_mpjpe_cm": {n: v.tolist() for n, v in collect.gt_errors(outputs, names, rs, skeleton).items()}}

    entries = []
    for a in artifacts:
        info = inspect_artifact(a.path)
        s = summaries[a.name]
        lat_summary = _latency_summary(lat, a.name, frames, frame_budget_ms, budgets, budgets_path)
        # an artifact passes on its accuracy verdict, with no latency verdict failing: without one (no
        # section for its precision, or it is the reference) it has not passed
        accuracy_passed = s["budget"]["passed"]
        latency_verdicts = [lat_summary["within_frame_budget"], lat_summary["budget"]["passed"]]
        entries.append({
            "name": a.name, "path": str(a.path), "precision": a.precision, "mode": a.mode, "bytes": a.bytes,
            "ort_bytes": a.ort_bytes, "sha256": a.sha256, "ops": info["ops"], "ops_total": int(sum(info["ops"].values())),
            "weight_precision": info["weight_precision"],
            "accuracy": {k: v for k, v in s.items() if k != "per_frame_angle_deg"},
            "latency": lat_summary,
            "is_reference": reference != "torch" and a.name == float_name,
            "passed": None if accuracy_passed is None else accuracy_passed and False not in latency_verdicts})

    card = dict(runners[float_name].card.raw)
    seconds["total"] = time.perf_counter() - started
    data = {
        "generated_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "checkpoint": {"name": Path(checkpoint.path).name, "path": str(checkpoint.path), "kind": checkpoint.kind,
                       "sha256": checkpoint.sha256 or "unknown", "metadata": checkpoint.metadata},
        "machine": machine_info(threads), "mode": mode,
        "reference": f"torch fp32 ({mode})" if reference == "torch" else float_name,
        "sequences": [{"name": rs.seq.name, "path": str(rs.path), "combo": rs.seq.combo, "frames": int(len(rs.seq.imu)),
                       "ground_truth": rs.gt_pose is not None} for rs in sequences],
        "budgets_file": str(budgets_path), "frame_budget_ms": frame_budget_ms, "fps": player["fps"],
        "artifacts_dir": str(artifacts_dir), "artifacts": entries, "skipped": skipped,
        "time_series": time_series, "latency": lat, "lookahead": lookahead_table, "player": player, "model_card": card, "seconds": seconds,
    }
    page = render(data)
    machine_readable = {k: v for k, v in data.items() if k not in ("player", "time_series")}
    machine_readable["latency"] = {k: v for k, v in lat.items() if k != "configs"}
    machine_readable["latency"]["configs"] = [{k: v for k, v in c.items() if k != "samples"} for c in lat["configs"]]
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(out_dir / DATA_NAME, lambda p: p.write_text(json.dumps(machine_readable, indent=1, default=_jsonable) + "\n"))
    atomic_write(out_dir / REPORT_NAME, lambda p: p.write_text(page, encoding="utf-8"))
    data["report_path"] = str(out_dir / REPORT_NAME)
    data["report_bytes"] = (out_dir / REPORT_NAME).stat().st_size
    return data


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return str(value)
