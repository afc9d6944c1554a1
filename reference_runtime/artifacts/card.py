"""The model card inside every artifact, and which artifact of an export directory to open.

One reader for every backend: parse_model_card validates the card against the facts this runtime
implements (format version, rate, window, scales, sites, mode, skeleton, floor, states).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reference_runtime.artifacts.manifest import (
    ARTIFACT_FORMATS, CARD_FORMAT_VERSION, CARD_KEY, MANIFEST_NAME, listed_artifact, load_manifest,
)
from reference_runtime.body.skeleton import Skeleton, skeleton_from_dict
from reference_runtime.constants import (
    ACC_SCALE, FPS, INCREMENTAL, LOOKAHEADS, ONLINE_MODES, OUTPUT_INDEX, OUTPUT_LAG_FRAMES, SITES, VEL_SCALE, WINDOW,
)
from reference_runtime.errors import InputError

# the manifest's artifact formats and their file suffixes; a picker lists those its caller can open
ONNX_FORMATS = ("onnx", "ort")


@dataclass(frozen=True)
class StateEntry:
    name: str
    input: str
    output: str
    shape: tuple[int, ...]
    initial: np.ndarray


@dataclass(frozen=True)
class ModelCard:
    mode: str
    precision: str
    lookahead: int      # frames between the newest input and the output row
    skeleton: Skeleton
    floor_y: float
    states: tuple[StateEntry, ...]
    raw: dict


@dataclass(frozen=True)
class ArtifactRef:
    path: Path
    mode: str | None        # from the manifest entry, when there was one
    precision: str | None
    manifest: Path | None
    lookahead: int | None = None  # the manifest entry's, for incremental artifacts


def check_listed_labels(ref: ArtifactRef, card: ModelCard) -> None:
    """A manifest that relabels an artifact's mode or lookahead is refused: the card's is what the graph
    does (and the card's mode is checked against the graph's inputs when it is opened)."""
    if ref.manifest is not None and ref.mode is not None and ref.mode != card.mode:
        raise InputError(ref.manifest, f"artifacts[{ref.path.name}].mode",
                         f"says {ref.mode}, but the artifact's model card says {card.mode}")
    if ref.manifest is not None and ref.lookahead is not None and ref.lookahead != card.lookahead:
        raise InputError(ref.manifest, f"artifacts[{ref.path.name}].lookahead",
                         f"says {ref.lookahead}, but the artifact's model card says {card.lookahead}")


def resolve_artifact(artifact, mode: str | None = None, precision: str | None = None, fmt: str | None = None,
                     formats: tuple[str, ...] = ONNX_FORMATS, lookahead: int | None = None) -> ArtifactRef:
    """The one artifact picker of both CLIs. A file (of one of `formats`, the forms the caller can
    open, in order of preference) is itself; a directory (or its manifest.json) -> the manifest entry
    of `mode` (default stream), `precision` (default fp32), format `fmt` (default: the first of
    `formats` it has) and, for incremental, `lookahead` (default: whichever is listed first; a lookahead
    without a mode picks incremental).
    Whatever a manifest lists is checked against it (sha256, bytes, inside the directory) before it
    is opened, and a file it lists must be the precision, format and lookahead asked for (an unlisted
    file's lookahead is its card's, which the caller checks once it is open)."""
    if lookahead is not None and mode not in (None, INCREMENTAL):
        raise InputError(None, "--lookahead", "applies to --mode incremental only (the window modes look 4 frames ahead)")
    if fmt is not None and fmt not in formats:
        raise InputError(None, "--format", f"expected one of {', '.join(formats)}, got {fmt!r}")
    allowed = (fmt,) if fmt else formats
    suffixes = {ARTIFACT_FORMATS[f] for f in allowed}
    path = Path(artifact)
    if (path.is_dir() and path.suffix != ".mlpackage") or path.name == MANIFEST_NAME:
        return _from_manifest(path, mode, precision or "fp32", allowed, lookahead)
    expected = " or ".join(sorted(suffixes))
    if not path.exists():
        raise InputError(path, None, f"artifact not found (expected an {expected} artifact or an export directory)")
    if path.suffix not in suffixes:
        raise InputError(path, None, f"expected an {expected} artifact or an export directory, got {path.suffix!r}")
    listed = listed_artifact(path)  # a file of an export directory is checked against its manifest too
    if listed is None:
        return ArtifactRef(path, None, None, None)
    manifest, entry = listed
    if precision is not None and entry.precision != precision:
        raise InputError(manifest.path, f"artifacts[{path.name}].precision",
                         f"is {entry.precision!r}; --precision asked for {precision!r}")
    if lookahead is not None and entry.lookahead != lookahead:
        raise InputError(manifest.path, f"artifacts[{path.name}].lookahead",
                         f"is {entry.lookahead!r}; --lookahead asked for {lookahead}")
    return ArtifactRef(manifest.verified(entry), entry.mode, entry.precision, manifest.path, entry.lookahead)


def _from_manifest(target: Path, mode: str | None, precision: str, formats: tuple[str, ...],
                   lookahead: int | None) -> ArtifactRef:
    manifest = load_manifest(target)
    mode = mode or ("stream" if lookahead is None else INCREMENTAL)
    candidates = [e for e in manifest.entries if e.mode == mode and e.precision == precision and e.format in formats
                  and (lookahead is None or e.lookahead == lookahead)]
    if not candidates:
        have = sorted({f"{e.mode}{'' if e.lookahead is None else f' (lookahead {e.lookahead})'}/{e.precision}/{e.format}"
                       for e in manifest.entries})
        asked = "" if lookahead is None else f", lookahead {lookahead}"
        raise InputError(manifest.path, "artifacts", f"no {'/'.join(formats)} artifact for mode {mode!r}, precision "
                                                     f"{precision!r}{asked}; has {', '.join(have)}")
    entry = min(candidates, key=lambda e: (formats.index(e.format), e.index))  # the preferred form, first listed
    return ArtifactRef(manifest.verified(entry), entry.mode, entry.precision, manifest.path, entry.lookahead)


def _card_field(card: dict, key: str, source, expected=None):
    if key not in card:
        raise InputError(source, f"model_card.{key}", "missing")
    value = card[key]
    if expected is not None and value != expected:
        raise InputError(source, f"model_card.{key}", f"expected {expected!r}, got {value!r}")
    return value


def _card_lookahead(card: dict, mode: str, source) -> int:
    """An incremental graph states its lookahead; a window graph's output lag is fixed by its window."""
    if mode == INCREMENTAL:
        lookahead = _card_field(card, "lookahead", source)
        if lookahead not in LOOKAHEADS or isinstance(lookahead, bool):
            raise InputError(source, "model_card.lookahead",
                             f"expected one of {', '.join(map(str, LOOKAHEADS))}, got {lookahead!r}")
        _card_field(card, "output_lag_frames", source, lookahead)
        return lookahead
    _card_field(card, "output_lag_frames", source, OUTPUT_LAG_FRAMES)
    return OUTPUT_LAG_FRAMES


CARD_FLOAT_TOLERANCE = 1e-6  # a card's float32 values, written as JSON, against what they were computed from
FEET_STATE = "last_feet"


def initial_state(name: str, shape: tuple[int, ...], skeleton: Skeleton) -> np.ndarray:
    """Where every step graph's state `name` starts: zeros, the feet at the skeleton's rest feet (the
    graph takes its own rest feet on the first call, and Core ML zero-fills its states, so zeros are a
    valid start as well). A card holding another start (a translation 5 m off) is refused."""
    return skeleton.rest_feet.astype(np.float32) if name == FEET_STATE else np.zeros(shape, dtype=np.float32)


def parse_model_card(text: str | None, source) -> ModelCard:
    """Validate the card against the facts this runtime implements."""
    if text is None:
        raise InputError(source, f"metadata.{CARD_KEY}", "missing: not a mobileposer-export step graph")
    try:
        card = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(source, f"metadata.{CARD_KEY}", f"not valid JSON ({exc.msg})") from None
    if not isinstance(card, dict):
        raise InputError(source, f"metadata.{CARD_KEY}", "expected a JSON object")
    _card_field(card, "format_version", source, CARD_FORMAT_VERSION)
    _card_field(card, "fps", source, FPS)
    _card_field(card, "window", source, WINDOW)
    _card_field(card, "output_index", source, OUTPUT_INDEX)
    _card_field(card, "acc_scale", source, ACC_SCALE)
    _card_field(card, "vel_scale", source, VEL_SCALE)
    _card_field(card, "sites", source, list(SITES))
    mode = _card_field(card, "mode", source)
    if mode not in ONLINE_MODES:
        raise InputError(source, "model_card.mode", f"expected one of {', '.join(ONLINE_MODES)}, got {mode!r}")
    lookahead = _card_lookahead(card, mode, source)
    skeleton = skeleton_from_dict(_card_field(card, "skeleton", source), f"{source}: model_card.skeleton")
    floor_y = _card_field(card, "floor_y", source)
    if not isinstance(floor_y, (int, float)) or not np.isfinite(floor_y):
        raise InputError(source, "model_card.floor_y", f"expected a finite number, got {floor_y!r}")
    if abs(floor_y - skeleton.floor_y) > CARD_FLOAT_TOLERANCE:  # the graph holds the skeleton's own floor
        raise InputError(source, "model_card.floor_y", f"is {floor_y:g}, but the card's skeleton stands on "
                                                       f"{skeleton.floor_y:g} (its lower rest foot), which its graph holds")
    raw_states = _card_field(card, "states", source)
    if not isinstance(raw_states, list) or not raw_states:
        raise InputError(source, "model_card.states", "expected a non-empty list")
    states = []
    for i, s in enumerate(raw_states):
        field = f"model_card.states[{i}]"
        if not isinstance(s, dict) or not all(k in s for k in ("name", "input", "output", "shape", "initial")):
            raise InputError(source, field, "expected name, input, output, shape, dtype and initial")
        if s.get("dtype", "float32") != "float32":
            raise InputError(source, f"{field}.dtype", f"expected float32, got {s['dtype']!r}")
        if not (isinstance(s["shape"], list) and all(isinstance(d, int) and not isinstance(d, bool) and d > 0
                                                       for d in s["shape"])):
            raise InputError(source, f"{field}.shape", f"expected a list of positive integers, got {s['shape']!r}")
        shape = tuple(s["shape"])
        try:
            initial = np.asarray(s["initial"], dtype=np.float32)
        except (TypeError, ValueError):
            raise InputError(source, f"{field}.initial", "expected a nested list of numbers") from None
        if initial.shape != shape:
            raise InputError(source, f"{field}.initial", f"expected shape {list(shape)}, got {list(initial.shape)}")
        start = initial_state(str(s["name"]), shape, skeleton)
        if start.shape != shape or np.abs(initial - start).max(initial=0.0) > CARD_FLOAT_TOLERANCE:
            raise InputError(source, f"{field}.initial", "expected every step graph's start: zeros, and the "
                                                         f"skeleton's rest feet for {FEET_STATE}")
        states.append(StateEntry(str(s["name"]), str(s["input"]), str(s["output"]), shape, initial))
        # the incremental graph keeps frames o..i: its lookahead is in this state's shape, where a card
        # edited to another lookahead cannot move it
        if mode == INCREMENTAL and s["name"] == "frames" and shape[:1] != (lookahead + 1,):
            raise InputError(source, "model_card.lookahead", f"says {lookahead}, but the graph keeps {shape[0]} "
                                                             f"frames (lookahead {shape[0] - 1})")
    return ModelCard(mode, str(card.get("precision", "")), lookahead, skeleton, float(floor_y), tuple(states), card)
