"""`mpx train`: train or fine-tune the four networks on the procedural motion library."""

from __future__ import annotations

import json
import platform
import shlex
import sys
import time
from pathlib import Path

import torch
import typer

from typing import Optional

from reference_runtime.constants import DEFAULT_LOOKAHEAD, LOOKAHEADS
from reference_runtime.errors import InputError
from reference_runtime.io.files import atomic_write, check_output_path, print_json

from mobileposer_export.model.checkpoints import OWN_FORMAT, file_sha256, save_checkpoint
from mobileposer_export.model.networks import parameter_count
from mobileposer_export.progress import frame_progress
from mobileposer_export.training.train import (
    KIND_SETS, MODULES, TRAIN_MODES, TrainConfig, checkpoint_metadata, train as run_training,
)
from mobileposer_export.cli_options import JsonFlag

FINETUNE_LR, FINETUNE_BATCH = 5e-5, 32
FINETUNE_MODULES = ("joints", "pose")  # the release does not fine-tune the translation modules


def _parse_modules(text: str) -> tuple[str, ...]:
    names = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in names if m not in MODULES]
    if bad or not names:
        raise InputError(None, "--modules", f"expected a comma-separated subset of {','.join(MODULES)}, got {text!r}")
    return names


def train(
    out: Path = typer.Option(..., "--out", help="Checkpoint to write (release key layout + metadata)."),
    steps: int = typer.Option(1000, min=1, help="Optimiser steps (fixed count: the run is reproducible)."),
    batch_size: int = typer.Option(32, min=0, help="Windows per step (the release uses 256 on a GPU; "
                                                   "0 with --mode incremental: its losses only)."),
    lr: float = typer.Option(None, help="Learning rate (default 1e-3; 5e-5 with --finetune)."),
    data_seed: int = typer.Option(1, min=1, help="Seed of the procedural training sequences (>= 1: seeds below 1_000_003 stay held out)."),
    seed: int = typer.Option(0, help="Seed of initial weights, batches, noise and dropout."),
    sequences: int = typer.Option(140, min=1, help="Number of procedural training sequences."),
    seconds: float = typer.Option(45.0, min=5.0, help="Length of each training sequence (s)."),
    modules: str = typer.Option(",".join(MODULES), help="Modules to train."),
    noise: float = typer.Option(0.0, min=0.0, max=1.0, help="Probability a window gets consumer-IMU noise."),
    kinds: str = typer.Option("base", help=f"Motion kinds of the training sequences: {', '.join(KIND_SETS)} "
                                           "(locomotion: pace changes, stops, turns, stairs, ... beside the base kinds)."),
    threads: int = typer.Option(1, min=1, help="torch CPU threads."),
    device: str = typer.Option("auto", help="auto (GPU when present), cpu or cuda."),
    init: Path = typer.Option(None, "--init", help="Start from this checkpoint's weights."),
    finetune: bool = typer.Option(False, help="Fine-tune as released: lr 5e-5, batch 32, joints + pose only "
                                                "(--mode incremental: every module in --modules)."),
    mode: str = typer.Option("window", help="window: the release's window losses; incremental (with --finetune): "
                                            "also the incremental mode's losses, with carried state (truncated BPTT)."),
    lookahead: Optional[int] = typer.Option(None, help=f"--mode incremental: the lookahead L trained for "
                                                       f"(frames, 0-4; default {DEFAULT_LOOKAHEAD})."),
    streams: int = typer.Option(8, min=1, help="--mode incremental: sequences run through the mode per step."),
    chunk: int = typer.Option(60, min=1, help="--mode incremental: calls trained per step (BPTT length)."),
    burn_in: int = typer.Option(120, min=0, help="--mode incremental: at most this many calls (random per step, "
                                                 "no gradient) build the carried state before the chunk."),
    state: Path = typer.Option(None, help="Resumable training state (default: OUT.state)."),
    resume: bool = typer.Option(False, help="Continue from --state if it exists."),
    checkpoint_every: int = typer.Option(100, min=1, help="Save the resumable state every N steps."),
    half: bool = typer.Option(False, help="Store the final weights as fp16 (loading restores fp32)."),
    manifest: Path = typer.Option(None, help="Also write a JSON manifest (seeds, steps, losses, time, command)."),
    as_json: JsonFlag = False,
):
    """Train MobilePoser's networks with the release's losses on synthesised IMU data.

    Example: mpx train --out model.pt --steps 900 --data-seed 0 --seed 0
    """
    if finetune and init is None:
        raise InputError(None, "--finetune", "needs --init CHECKPOINT to fine-tune from")
    chosen = _parse_modules(modules)
    if kinds not in KIND_SETS:
        raise InputError(None, "--kinds", f"expected one of {', '.join(KIND_SETS)}, got {kinds!r}")
    if mode not in TRAIN_MODES:
        raise InputError(None, "--mode", f"expected one of {', '.join(TRAIN_MODES)}, got {mode!r}")
    incremental = mode == "incremental"
    if incremental and not finetune:
        raise InputError(None, "--mode", "incremental fine-tunes a trained checkpoint: needs --finetune --init CHECKPOINT")
    if batch_size == 0 and not incremental:
        raise InputError(None, "--batch-size", "0 (no window losses) applies to --mode incremental only")
    if lookahead is not None and not incremental:
        raise InputError(None, "--lookahead", "applies to --mode incremental only (the window losses look 4 frames ahead)")
    if lookahead is not None and lookahead not in LOOKAHEADS:
        raise InputError(None, "--lookahead", f"expected one of {','.join(map(str, LOOKAHEADS))}, got {lookahead}")
    if finetune and not incremental:
        # incremental keeps contact and velocity: its translation depends on their carried-state inputs too
        chosen = tuple(m for m in chosen if m in FINETUNE_MODULES)
    config = TrainConfig(steps=steps, batch_size=FINETUNE_BATCH if finetune and batch_size == 32 else batch_size,
                         lr=lr if lr is not None else (FINETUNE_LR if finetune else 1e-3), data_seed=data_seed,
                         seed=seed, sequences=sequences, seconds=seconds, modules=chosen, threads=threads,
                         checkpoint_every=checkpoint_every, noise=noise, finetune=finetune,
                         init_from=str(init) if init else None, kinds=kinds, mode=mode,
                         lookahead=DEFAULT_LOOKAHEAD if lookahead is None else lookahead, streams=streams, chunk=chunk,
                         burn_in=burn_in)
    state_path = state or out.with_name(out.name + ".state")
    # distinct outputs, none of them the checkpoint it starts from, each writable, before any training
    outputs = [(out, "--out"), (state_path, "--state"), *(((manifest, "--manifest"),) if manifest is not None else ())]
    for index, (path, option) in enumerate(outputs):
        check_output_path(path, (init, *(other for other, _ in outputs[:index])), option=option)
    _check_replaceable(out, lambda raw: raw.get("format") == OWN_FORMAT, "an mpx checkpoint")
    _check_replaceable(state_path, lambda raw: {"model", "optimizers", "step", "config"} <= set(raw), "an mpx training state")
    if manifest is not None and manifest.exists():
        _check_replaceable_json(manifest)

    def log(entry, seconds):
        text = " ".join(f"{k}={v}" for k, v in entry.items()) + f" seconds={seconds:.1f}"
        typer.echo(f"[train] {text}", err=True)
        sys.stderr.flush()

    started = time.time()
    result = run_training(config, state_path, device=device, resume=resume, progress=frame_progress, log=log)
    meta = checkpoint_metadata(config, result.step, result.history)
    save_checkpoint(out, result.model, meta, half=half)
    summary = {"checkpoint": str(out), "sha256": file_sha256(out), "steps": result.step,
               "train_seconds": round(result.seconds, 1), "final_losses": result.history[-1] if result.history else {},
               "parameters": parameter_count(result.model), "state": str(state_path)}
    if manifest is not None:
        record = {
            **summary,
            "config": config.to_dict(),
            "command": "mpx train " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 1 else "mpx train",
            "fp16_storage": half,
            # a resumed run equals an uninterrupted one: step k depends only on (seed, k)
            "resumed_from_step": result.resumed_from,
            "loss_history": result.history,
            "wall_seconds_this_invocation": round(time.time() - started, 1),
            "environment": {"torch": torch.__version__, "python": platform.python_version(),
                            "machine": platform.machine(), "threads": threads, "device": device},
        }
        atomic_write(manifest, lambda tmp: tmp.write_text(json.dumps(record, indent=2) + "\n"))
    if as_json:
        print_json(summary)
    else:
        losses = ", ".join(f"{k} {v:.4f}" for k, v in summary["final_losses"].items() if k not in ("step", "seconds"))
        typer.echo(f"wrote {out} after {result.step} steps in {result.seconds:.0f} s ({losses})")


def register(app: typer.Typer) -> None:
    app.command()(train)


def _check_replaceable(path: Path, ours, what: str) -> None:
    """mpx train replaces only its own files: an existing `path` must load as `what`."""
    if not path.exists():
        return
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # torch raises many types for a file that is not its own
        raw = None
    if not (isinstance(raw, dict) and ours(raw)):
        raise InputError(path, None, f"exists and is not {what}; refusing to overwrite it")


def _check_replaceable_json(path: Path) -> None:
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        raw = None
    if not (isinstance(raw, dict) and "checkpoint" in raw and "config" in raw):
        raise InputError(path, "--manifest", "exists and is not an mpx train manifest; refusing to overwrite it")
