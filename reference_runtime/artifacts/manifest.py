"""The one reader of an export directory's manifest.json (mpx export writes it).

Every entry's path is relative and resolves, symlinks included, inside the export directory; an
entry's file is handed out only once its sha256 and size match the manifest (`Manifest.verified`),
so whatever judges an artifact judges the bytes the export wrote, not a file swapped in since.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from reference_runtime.constants import INCREMENTAL, LOOKAHEADS, MANIFEST_NAME, ONLINE_MODES
from reference_runtime.errors import InputError
from reference_runtime.io.files import file_sha256, read_json

ARTIFACT_FORMATS = {"onnx": ".onnx", "ort": ".ort", "coreml": ".mlpackage"}  # format -> file suffix

CARD_KEY = "model_card"  # the metadata key of the model card in every artifact (ONNX and Core ML)
CARD_FORMAT_VERSION = 1


def artifact_digest(path) -> tuple[str, int]:
    """(sha256, bytes) of a file, or of a directory artifact (.mlpackage).

    For a directory the hash covers every file's relative path and contents, in sorted order:
    sha256 over lines "<relative path>\\0<sha256 of file>\\n".
    """
    path = Path(path)
    if path.is_file():
        return file_sha256(path), path.stat().st_size
    if not path.is_dir():
        raise InputError(path, None, "artifact not found")
    digest = hashlib.sha256()
    total = 0
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        file_sha, size = artifact_digest(file)
        digest.update(f"{file.relative_to(path).as_posix()}\0{file_sha}\n".encode())
        total += size
    return digest.hexdigest(), total


@dataclass(frozen=True)
class ListedFile:
    """A file the manifest lists with its hash: an artifact, or a companion (the ORT operator config)."""
    field: str       # where it is in the manifest: artifacts[i] or artifacts[i].required_operators
    path: Path       # export directory / the listed relative path
    sha256: str
    bytes: int


@dataclass(frozen=True)
class ManifestEntry:
    index: int
    path: Path
    format: str
    precision: str
    mode: str
    raw: dict
    files: tuple[ListedFile, ...]  # the artifact itself first
    lookahead: int | None = None  # an incremental artifact's (the window modes' is fixed)

    @property
    def sha256(self) -> str:
        return self.files[0].sha256

    @property
    def bytes(self) -> int:
        return self.files[0].bytes


@dataclass(frozen=True)
class Manifest:
    path: Path  # the manifest.json
    root: Path  # the export directory
    raw: dict
    entries: tuple[ManifestEntry, ...]

    def verified(self, entry: ManifestEntry) -> Path:
        """The entry's artifact, after checking it and its companions against the manifest."""
        for listed in entry.files:
            self._check(listed)
        return entry.path

    def verify_all(self) -> None:
        for entry in self.entries:
            self.verified(entry)

    def entry_for(self, artifact) -> ManifestEntry | None:
        """The entry listing `artifact` (a path into this directory), or None."""
        target = Path(artifact).resolve()
        return next((e for e in self.entries if e.path.resolve() == target), None)

    def _check(self, listed: ListedFile) -> None:
        path = listed.path
        try:
            exists = path.exists()
        except OSError as exc:  # a name longer than the file system allows
            raise InputError(self.path, f"{listed.field}.path", f"not a usable file name ({exc.strerror})") from None
        if not exists:
            raise InputError(self.path, f"{listed.field}.path", f"{path} does not exist")
        if path.is_dir():  # a package: none of its files may lead out of the directory either
            for file in path.rglob("*"):
                _inside(self, file, f"{listed.field}.path")
        sha, size = artifact_digest(path)
        if sha != listed.sha256:
            raise InputError(path, f"{listed.field}.sha256",
                             f"the file does not match {self.path}: sha256 {sha[:16]}…, {size} bytes; "
                             f"the manifest lists {listed.sha256[:16]}…, {listed.bytes} bytes "
                             "(modified, replaced or truncated since the export)")
        if size != listed.bytes:
            raise InputError(path, f"{listed.field}.bytes",
                             f"{size} bytes, but {self.path} lists {listed.bytes} for the same sha256")


def _inside(manifest: Manifest, path: Path, field: str) -> None:
    root = manifest.root.resolve()
    resolved = path.resolve()
    if resolved == root or root not in resolved.parents:
        raise InputError(manifest.path, field, f"{path} resolves to {resolved}, outside the export directory {root}")


def _string(manifest_path: Path, item: dict, key: str, field: str) -> str:
    value = item.get(key)
    if not isinstance(value, str) or not value:
        raise InputError(manifest_path, f"{field}.{key}", "missing or not a string")
    return value


def _listed(manifest: Manifest, item: dict, field: str) -> ListedFile:
    rel = _string(manifest.path, item, "path", field)
    if Path(rel).is_absolute():
        raise InputError(manifest.path, f"{field}.path", f"expected a path relative to the export directory, got {rel!r}")
    path = manifest.root / rel
    try:
        _inside(manifest, path, f"{field}.path")
    except (OSError, ValueError) as exc:  # a NUL byte, a name longer than the file system allows
        raise InputError(manifest.path, f"{field}.path", f"not a usable file name ({type(exc).__name__}: {exc})") from None
    sha = _string(manifest.path, item, "sha256", field)
    size = item.get("bytes")
    if not isinstance(size, int) or isinstance(size, bool) or size < 0:
        raise InputError(manifest.path, f"{field}.bytes", "missing or not a non-negative integer")
    return ListedFile(field, path, sha, size)


def _lookahead(manifest_path: Path, item: dict, field: str, mode: str) -> int | None:
    """An incremental entry's lookahead (mpx export writes it); no other mode's entry has one."""
    if "lookahead" not in item:
        if mode == INCREMENTAL:
            raise InputError(manifest_path, f"{field}.lookahead", "missing: an incremental artifact states its lookahead")
        return None
    value = item["lookahead"]
    if mode != INCREMENTAL:
        raise InputError(manifest_path, f"{field}.lookahead", f"only incremental artifacts have one; this is {mode}")
    if isinstance(value, bool) or value not in LOOKAHEADS:
        raise InputError(manifest_path, f"{field}.lookahead", f"expected one of {', '.join(map(str, LOOKAHEADS))}, got {value!r}")
    return value


def listed_modes_and_precisions(artifacts: list[dict]) -> tuple[list[str], list[str]]:
    """The modes and precisions of a manifest's artifacts, in their order: what its card states (asking
    for int8 also writes coreml-w8 packages, which a card of the asked-for list missed)."""
    return (list(dict.fromkeys(a["mode"] for a in artifacts)), list(dict.fromkeys(a["precision"] for a in artifacts)))


def _check_common_card(path: Path, raw: dict) -> None:
    """The manifest's own card states the modes and precisions its entries list, no other."""
    card = raw.get("model_card")
    if card is None:
        return
    if not isinstance(card, dict):
        raise InputError(path, "model_card", f"expected an object, got {type(card).__name__}")
    for key, listed in zip(("mode", "precision"), listed_modes_and_precisions(raw["artifacts"])):
        stated = card.get(key)
        if not isinstance(stated, list) or sorted(map(str, stated)) != sorted(listed):
            raise InputError(path, f"model_card.{key}", f"says {stated!r}, but the artifacts listed are {listed}")


def load_manifest(target) -> Manifest:
    """An export directory's manifest (`target` is the directory or its manifest.json), every entry's
    shape and path checked; no file is hashed until an entry is used (`Manifest.verified`)."""
    path = Path(target)
    if path.is_dir():
        path = path / MANIFEST_NAME
    if not path.is_file():
        raise InputError(path, None, "manifest not found; not an mpx export directory")
    raw = read_json(path, "manifest")
    if not isinstance(raw, dict) or not isinstance(raw.get("artifacts"), list):
        raise InputError(path, "artifacts", "expected a list of artifacts")
    if not raw["artifacts"]:
        raise InputError(path, "artifacts", "lists no artifacts; an export holds at least one")
    manifest = Manifest(path, path.parent, raw, ())
    entries = []
    first_listed: dict[Path, str] = {}
    for i, item in enumerate(raw["artifacts"]):
        field = f"artifacts[{i}]"
        if not isinstance(item, dict):
            raise InputError(path, field, f"expected an object, got {type(item).__name__}")
        records = [(field, item)] + [(f"{field}.{key}", value) for key, value in item.items()
                                     if isinstance(value, dict) and "sha256" in value]
        files = [_listed(manifest, record, where) for where, record in records]
        for (where, _), listed in zip(records, files):
            # a second entry for one file could claim another precision or mode for it
            if listed.path in first_listed:
                raise InputError(path, where, f"lists {listed.path.name} again (first at {first_listed[listed.path]})")
            first_listed[listed.path] = where
        mode = _string(path, item, "mode", field)
        if mode not in ONLINE_MODES:
            raise InputError(path, f"{field}.mode", f"expected one of {', '.join(ONLINE_MODES)}, got {mode!r}")
        fmt = _string(path, item, "format", field)
        if ARTIFACT_FORMATS.get(fmt) != files[0].path.suffix.lower():
            raise InputError(path, f"{field}.format", f"{fmt!r} is not the format of {files[0].path.name}; "
                                                      f"formats: {', '.join(f'{k} ({v})' for k, v in ARTIFACT_FORMATS.items())}")
        entries.append(ManifestEntry(i, files[0].path, fmt, _string(path, item, "precision", field), mode, item,
                                     tuple(files), _lookahead(path, item, field, mode)))
    _check_common_card(path, raw)
    return Manifest(path, path.parent, raw, tuple(entries))


def listed_artifact(artifact) -> tuple[Manifest, ManifestEntry] | None:
    """The manifest and entry of an artifact that sits in an export directory (itself, or the file a
    symlink to it names), or None when no manifest.json lies beside it or the manifest does not list it."""
    artifact = Path(artifact)
    for candidate in dict.fromkeys((artifact, artifact.resolve())):  # a symlink to a listed file is that file
        if (candidate.parent / MANIFEST_NAME).is_file():
            manifest = load_manifest(candidate.parent)
            entry = manifest.entry_for(candidate)
            if entry is not None:
                return manifest, entry
    return None


def verify_listed(artifact) -> Path:
    """`artifact`, checked against its export's manifest when one lists it."""
    found = listed_artifact(artifact)
    if found is not None:
        manifest, entry = found
        manifest.verified(entry)
    return Path(artifact)
