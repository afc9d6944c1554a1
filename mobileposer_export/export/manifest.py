"""Writing DIR/manifest.json entries: each artifact with its hash and size. Reading and checking a
manifest is reference_runtime.artifacts.manifest' job (the runtime and every mpx command share that reader)."""

from __future__ import annotations

import re
from pathlib import Path

from reference_runtime.artifacts.manifest import MANIFEST_NAME, artifact_digest
from reference_runtime.errors import InputError

# What marks a manifest.json as ours (another tool's manifest.json must never be taken for an export).
GENERATOR = "mpx export"
MANIFEST_FORMAT = "mobileposer-export-manifest"
MANIFEST_FORMAT_VERSION = 1


# the names mpx export gives its files: MODE_PRECISION(.onnx|.ort|.required_operators.config) and
# MODE_PRECISION_TARGET.mlpackage; a listed file named otherwise is not one it wrote
EXPORT_FILE_NAME = re.compile(r"(stream|compat|incremental)_[a-z0-9-]+"
                              r"(\.onnx|\.ort|\.required_operators\.config|_ios1[78]\.mlpackage)")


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
            if not EXPORT_FILE_NAME.fullmatch(name):  # a manifest can be edited to list anyone's file
                raise InputError(manifest_path, f"artifacts[{index}].path",
                                 f"{name!r} is not a name mpx export gives its files; not replacing this export")
            target = export_dir / name
            if target.is_symlink() or (target.exists() and artifact_digest(target) != (item.get("sha256"), item.get("bytes"))):
                raise InputError(target, None, "was changed after the export (not what mpx export wrote); "
                                               "refusing to replace it; move it away first")
            names.append(name)
    return list(dict.fromkeys(names))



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
