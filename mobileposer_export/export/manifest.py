"""DIR/manifest.json: the artifacts of one export, each with its hash and size, and the model card."""

from __future__ import annotations

import hashlib
from pathlib import Path

from reference_runtime.errors import InputError
from reference_runtime.io import load_manifest_file

MANIFEST_NAME = "manifest.json"
# What marks a manifest.json as ours (another tool's manifest.json must never be taken for an export).
GENERATOR = "mpx export"
MANIFEST_FORMAT = "mobileposer-export-manifest"
MANIFEST_FORMAT_VERSION = 1


def is_export_manifest(manifest) -> bool:
    return (isinstance(manifest, dict) and manifest.get("generator") == GENERATOR
            and manifest.get("format") == MANIFEST_FORMAT and isinstance(manifest.get("artifacts"), list))


def owned_files(export_dir: Path, manifest: dict) -> list[str]:
    """The files an earlier export wrote (its manifest and every artifact and companion it lists),
    each still as written; anything else is refused, since --force must replace only our own files."""
    manifest_path = export_dir / MANIFEST_NAME
    names = [MANIFEST_NAME]
    for index, entry in enumerate(manifest["artifacts"]):
        items = [entry] + [v for v in entry.values() if isinstance(v, dict) and "sha256" in v] if isinstance(entry, dict) else [entry]
        for item in items:
            name = item.get("path") if isinstance(item, dict) else None
            if not isinstance(name, str) or Path(name).name != name or name in ("", ".", ".."):
                raise InputError(manifest_path, f"artifacts[{index}].path",
                                 f"expected a file name in the export directory, got {name!r}; not replacing this export")
            target = export_dir / name
            if target.is_symlink() or (target.exists() and artifact_digest(target) != (item.get("sha256"), item.get("bytes"))):
                raise InputError(target, None, "was changed after the export (not what mpx export wrote); "
                                               "refusing to replace it; move it away first")
            names.append(name)
    return list(dict.fromkeys(names))


def artifact_digest(path) -> tuple[str, int]:
    """(sha256, bytes) of a file, or of a directory artifact (.mlpackage).

    For a directory the hash covers every file's relative path and contents, in sorted order:
    sha256 over lines "<relative path>\\0<sha256 of file>\\n".
    """
    path = Path(path)
    if path.is_file():
        digest = hashlib.sha256()
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                digest.update(chunk)
        return digest.hexdigest(), path.stat().st_size
    if not path.is_dir():
        raise InputError(path, None, "artifact not found")
    digest = hashlib.sha256()
    total = 0
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        file_sha, size = artifact_digest(file)
        digest.update(f"{file.relative_to(path).as_posix()}\0{file_sha}\n".encode())
        total += size
    return digest.hexdigest(), total


def artifact_entry(root: Path, path: Path, fmt: str, precision: str, mode: str, state: str, **extra) -> dict:
    sha, size = artifact_digest(path)
    entry = {"path": path.relative_to(root).as_posix(), "format": fmt, "precision": precision, "mode": mode,
             "state": state, "sha256": sha, "bytes": size}
    for key, value in extra.items():
        if isinstance(value, Path):  # a companion file (the ORT required-operators config)
            value_sha, value_size = artifact_digest(value)
            entry[key] = {"path": value.relative_to(root).as_posix(), "sha256": value_sha, "bytes": value_size}
        else:
            entry[key] = value
    return entry


def load_manifest(export_dir) -> dict:
    return load_manifest_file(Path(export_dir) / MANIFEST_NAME)


def verify_manifest(export_dir) -> list[str]:
    """Problems found: missing artifacts, or hashes and sizes that do not match the files."""
    export_dir = Path(export_dir)
    problems = []
    for entry in load_manifest(export_dir)["artifacts"]:
        items = [entry] + [v for v in entry.values() if isinstance(v, dict) and "sha256" in v]
        for item in items:
            target = export_dir / item["path"]
            if not target.exists():
                problems.append(f"{item['path']}: missing")
                continue
            sha, size = artifact_digest(target)
            if sha != item["sha256"] or size != item["bytes"]:
                problems.append(f"{item['path']}: sha256/bytes do not match the manifest")
    return problems
