"""Writing DIR/manifest.json entries: each artifact with its hash and size. Reading and checking a
manifest is reference_runtime.artifacts' job (the runtime and every mpx command share that reader)."""

from __future__ import annotations

from pathlib import Path

from reference_runtime.artifacts import MANIFEST_NAME, artifact_digest  # noqa: F401  (MANIFEST_NAME: for the writer)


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
