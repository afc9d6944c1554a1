"""`mpx export`: every requested artifact of one checkpoint into DIR, with DIR/manifest.json, atomically."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import stat
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from reference_runtime.artifacts.config import COREML_CONVERTED, Precision, load_plan
from reference_runtime.artifacts.manifest import listed_modes_and_precisions
from reference_runtime.constants import DEFAULT_LOOKAHEAD, INCREMENTAL, LOOKAHEADS, WINDOW_MODES
from reference_runtime.errors import InputError
from reference_runtime.io.files import check_output_path, read_json
from reference_runtime.body.skeleton import Skeleton

from mobileposer_export.model.checkpoints import Checkpoint
from mobileposer_export.progress import frame_progress
from mobileposer_export.export.card import build_model_card, graph_layout
from mobileposer_export.export.manifest import (
    GENERATOR, MANIFEST_FORMAT, MANIFEST_FORMAT_VERSION, MANIFEST_NAME, artifact_entry, is_export_manifest, owned_files,
)
from mobileposer_export.export.step_graph import StepGraph

FORMATS = ("onnx", "coreml")


def parse_list(value: str, allowed: tuple[str, ...], option: str) -> list[str]:
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise InputError(None, option, f"expected a comma-separated list from {', '.join(allowed)}; got nothing")
    unknown = [v for v in items if v not in allowed]
    if unknown:
        raise InputError(None, option, f"unknown value(s) {', '.join(unknown)}; expected some of {', '.join(allowed)}")
    return list(dict.fromkeys(items))


@dataclass
class ExportReport:
    manifest: dict
    seconds: dict[str, float] = field(default_factory=dict)  # artifact path -> seconds to build it
    total_seconds: float = 0.0


def _common_card(checkpoint: Checkpoint, skeleton: Skeleton, modes, precisions, lookahead) -> dict:
    card = build_model_card(mode=modes[0], precision=precisions[0], checkpoint_sha256=checkpoint.sha256,
                            skeleton=skeleton, lookahead=lookahead if modes[0] == INCREMENTAL else None)
    # the manifest's card covers every artifact; each artifact's own card names its one mode and precision
    card["mode"] = list(modes)
    card["precision"] = list(precisions)
    return card


def export_artifacts(checkpoint: Checkpoint, skeleton: Skeleton, out_dir, modes=WINDOW_MODES,
                     formats=FORMATS, precisions=("fp32",), progress: bool = True, plan_path=None,
                     calibration_paths=None, force: bool = False, lookahead: int | None = None) -> ExportReport:
    """Build every artifact in a temporary directory beside out_dir, then move it into place.

    out_dir must be new, empty, or (with `force`) an earlier export, of which only the files its
    manifest lists are replaced; other files there are kept. Any other existing directory is refused.
    One export at a time holds out_dir (a lock beside it). Quantized artifacts are made from the fp32
    ones (built in staging/.fp32 when fp32 itself was not asked for); `plan_path` is the per-node plan
    for ONNX `mixed` (a plan names the nodes of one graph: with incremental, of the incremental one).
    `lookahead`: the incremental graph's, 0-4 (default 4); it is refused without incremental.
    """
    # the lock, the staging directory and the rename all act where the path, links followed, points
    out_dir = Path(os.path.realpath(out_dir))
    if lookahead is not None and INCREMENTAL not in modes:
        raise InputError(None, "--lookahead", "applies to --mode incremental only (the window modes look 4 frames ahead)")
    if lookahead is not None and lookahead not in LOOKAHEADS:
        raise InputError(None, "--lookahead", f"expected one of {', '.join(map(str, LOOKAHEADS))}, got {lookahead}")
    lookahead = DEFAULT_LOOKAHEAD if lookahead is None and INCREMENTAL in modes else lookahead
    precisions = [Precision(p) for p in precisions]
    if "onnx" in formats and "mixed" in precisions and plan_path is None:
        raise InputError(None, "--plan", "--precision mixed needs --plan PLAN.json for ONNX (write one with mpx quantize --auto)")
    if not any((p.onnx_form if f == "onnx" else p.coreml_form) for f in formats for p in precisions):
        raise InputError(None, "--precision", f"none of {', '.join(precisions)} exists in format(s) {', '.join(formats)}")
    if plan_path is not None and "mixed" in precisions:
        load_plan(plan_path)  # a bad plan is refused before anything is built
    check_output_path(out_dir, (checkpoint.path, plan_path, *(calibration_paths or ())), directory=True)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with _output_lock(out_dir):
        return _export_locked(checkpoint, skeleton, out_dir, modes, formats, precisions, progress, plan_path,
                              calibration_paths, _previous_export(out_dir, force), lookahead)


def _step_graph(model, skeleton: Skeleton, mode: str, lookahead: int | None):
    if mode == INCREMENTAL:
        from mobileposer_export.export.incremental_graph import IncrementalStepGraph
        return IncrementalStepGraph(model, skeleton, lookahead).eval()
    return StepGraph(model, skeleton, mode, pruned=True).eval()


def _export_locked(checkpoint, skeleton, out_dir: Path, modes, formats, precisions, progress, plan_path,
                   calibration_paths, previous: list[str] | None, lookahead: int | None) -> ExportReport:
    source_sha = checkpoint.sha256 or "unknown"
    if not checkpoint.sha256:
        checkpoint = Checkpoint(checkpoint.state_dict, checkpoint.kind, checkpoint.path, source_sha, checkpoint.metadata)
    model = checkpoint.build_model()
    steps = {mode: _step_graph(model, skeleton, mode, lookahead) for mode in modes}
    initial = {mode: graph_layout(mode, skeleton, lookahead if mode == INCREMENTAL else None)[1] for mode in modes}

    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.export-", dir=out_dir.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(staging, 0o777 & ~umask)  # mkdtemp makes it private; the export is an ordinary directory
    tasks: list[tuple[str, Callable[[], list[dict]]]] = []

    def card_for(mode, precision):
        return build_model_card(mode=mode, precision=precision, checkpoint_sha256=source_sha, skeleton=skeleton,
                                lookahead=lookahead if mode == INCREMENTAL else None)

    def listed(path, fmt, precision, mode, state, **extra):
        if mode == INCREMENTAL:  # the picker tells incremental artifacts of different lookaheads apart by it
            extra["lookahead"] = lookahead
        return artifact_entry(staging, path, fmt, precision, mode, state, **extra)

    base_dir = staging / ".fp32"

    def fp32_path(mode, suffix):
        """Where the fp32 artifact a quantized one is derived from lives (in the export or aside)."""
        return (staging if "fp32" in precisions else base_dir) / f"{mode}_fp32{suffix}"

    def onnx_task(mode, precision):
        from mobileposer_export.export.onnx_export import convert_to_ort, export_onnx
        entries = []
        source = fp32_path(mode, ".onnx")
        if not source.exists():
            source.parent.mkdir(exist_ok=True)
            export_onnx(steps[mode], initial[mode], source, card_for(mode, "fp32"))
        path = staging / f"{mode}_{precision}.onnx"
        if precision != "fp32":
            from mobileposer_export.quantize.artifact import quantize_artifact
            quantize_artifact(source, path, precision, plan_path=plan_path, sequence_paths=calibration_paths)
        ort_path, config = convert_to_ort(path, staging / f"{mode}_{precision}.ort")
        entries.append(listed(path, "onnx", precision, mode, "explicit"))
        entries.append(listed(ort_path, "ort", precision, mode, "explicit", required_operators=config))
        return entries

    def coreml_task(mode, precision, target, state):
        from mobileposer_export.export.coreml_export import convert_coreml
        path = staging / f"{mode}_{precision}_{target}.mlpackage"
        if precision in COREML_CONVERTED:
            convert_coreml(steps[mode], initial[mode], path, card_for(mode, precision), target, precision)
        else:
            from mobileposer_export.quantize.coreml_quant import compress_mlpackage
            source = fp32_path(mode, f"_{target}.mlpackage")
            if not source.exists():
                source.parent.mkdir(exist_ok=True)
                convert_coreml(steps[mode], initial[mode], source, card_for(mode, "fp32"), target, "fp32")
            compress_mlpackage(source, path, precision)
        return [listed(path, "coreml", precision, mode, state, target=target)]

    for mode in modes:
        for requested in precisions:
            if "onnx" in formats and requested.onnx_form:
                precision = requested.onnx_form
                tasks.append((f"{mode}_{precision}.onnx + .ort", lambda m=mode, p=precision: onnx_task(m, p)))
            if "coreml" in formats and requested.coreml_form:
                precision = requested.coreml_form
                for target, state in (("ios17", "explicit"), ("ios18", "mlstate")):
                    tasks.append((f"{mode}_{precision}_{target}.mlpackage",
                                  lambda m=mode, p=precision, t=target, st=state: coreml_task(m, p, t, st)))
    tasks = list(dict(tasks).items())  # int8 and coreml-w8 both asked for: build the package once

    started = time.perf_counter()
    seconds: dict[str, float] = {}
    artifacts: list[dict] = []
    try:
        for label, task in frame_progress(tasks, "export", total=len(tasks)) if progress else tasks:
            t0 = time.perf_counter()
            entries = task()
            for entry in entries:
                seconds[entry["path"]] = time.perf_counter() - t0
            artifacts.extend(entries)
        shutil.rmtree(base_dir, ignore_errors=True)
        manifest = {"generator": GENERATOR, "format": MANIFEST_FORMAT, "format_version": MANIFEST_FORMAT_VERSION,
                    "artifacts": artifacts,
                    "model_card": _common_card(checkpoint, skeleton, *listed_modes_and_precisions(artifacts), lookahead)}
        (staging / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1) + "\n")
        _install(staging, out_dir, previous)
    finally:
        shutil.rmtree(staging, ignore_errors=True)  # gone already when it was renamed into place
    return ExportReport(manifest, seconds, time.perf_counter() - started)


@contextlib.contextmanager
def _output_lock(out_dir: Path):
    """An exclusive lock on out_dir for the whole export: a second writer is refused, naming the holder.

    The lock file sits beside out_dir and is removed while still locked, so nothing is left behind;
    a process that opened it just before is told by the inode check to take a fresh one."""
    lock_path = out_dir.parent / f".{out_dir.name}.mpx-lock"
    while True:
        try:  # never through a symlink (it wrote a pid into the file it named) nor onto a directory
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
        except OSError as exc:
            raise InputError(lock_path, None, f"cannot be this export's lock file ({exc.strerror}); "
                                              "remove it if no mpx export is running") from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise InputError(lock_path, None, "is not a regular file, so it cannot be this export's lock file")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise InputError(out_dir, None, f"another mpx export (pid {holder}) is writing it; "
                                            f"wait for it to finish (lock {lock_path})") from None
        try:
            current = os.stat(lock_path)
        except FileNotFoundError:
            current = None
        if current is not None and os.path.samestat(os.fstat(fd), current):
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield
    finally:
        os.unlink(lock_path)
        os.close(fd)


def _previous_export(out_dir: Path, force: bool) -> list[str] | None:
    """None: out_dir is absent. Else the names of the files of out_dir that this export may replace
    (those of an earlier export with --force; none in an empty directory)."""
    if not out_dir.exists():
        return None
    if not any(out_dir.iterdir()):
        return []
    manifest_path = out_dir / MANIFEST_NAME
    manifest = read_json(manifest_path, "manifest") if manifest_path.is_file() else None
    if not is_export_manifest(manifest):
        what = ("its manifest.json does not name mpx export as its generator" if manifest_path.is_file()
                else "it is not an mpx export (no manifest.json)")
        raise InputError(out_dir, None, f"exists and is not empty, and {what}; refusing to write into it "
                                        f"(choose a new or empty directory)")
    if not force:
        raise InputError(out_dir, None, "holds an earlier mpx export; pass --force to replace its files "
                                        "(other files there are kept)")
    return owned_files(out_dir, manifest)


def _install(staging: Path, out_dir: Path, previous: list[str] | None) -> None:
    """Put the new export in place. Into an absent out_dir: one rename. Otherwise the earlier export's
    own files are moved aside, the new ones moved in (manifest last), and only then the old removed;
    a name that exists and is not the earlier export's is refused before anything moves."""
    if previous is None:
        try:
            staging.rename(out_dir)  # onto nothing or an empty directory only: never over files
        except OSError:
            raise InputError(out_dir, None, "appeared, not empty, while the export ran; not replacing it") from None
        return
    if previous and _previous_export(out_dir, force=True) != previous:  # hashed again: edited while we ran?
        raise InputError(out_dir, None, "its earlier export changed while this one ran; not replacing it")
    names = sorted((p.name for p in staging.iterdir()), key=lambda n: n == MANIFEST_NAME)
    for name in names:
        target = out_dir / name
        if (target.exists() or target.is_symlink()) and name not in previous:
            raise InputError(target, None, "exists and was not written by mpx export; refusing to overwrite it")
    aside = Path(tempfile.mkdtemp(prefix=".mpx-replaced-", dir=out_dir))
    moved_aside: list[str] = []
    moved_in: list[str] = []
    try:
        for name in previous:
            if (out_dir / name).exists():
                (out_dir / name).rename(aside / name)
                moved_aside.append(name)
        for name in names:
            (staging / name).rename(out_dir / name)
            moved_in.append(name)
    except BaseException:
        for name in reversed(moved_in):
            (out_dir / name).rename(staging / name)
        for name in moved_aside:
            (aside / name).rename(out_dir / name)
        aside.rmdir()
        raise
    shutil.rmtree(aside, ignore_errors=True)
