"""Reading model inputs and writing outputs, with clear errors and atomic writes."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from .constants import IMU_DIM
from .errors import InputError


def file_sha256(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def read_json(path, what: str):
    """A JSON file's value; an unreadable file or bad JSON is an InputError naming `what` it was to be."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(path, None, f"cannot read {what} ({exc.strerror})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, None, f"not valid JSON ({exc.msg} at line {exc.lineno})") from None


def load_npz(path) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.exists():
        raise InputError(path, None, "file not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise InputError(path, None, f"not a readable .npz archive ({exc})") from None


def require_array(data: dict, key: str, source, shape_tail=None, ndim=None, finite=True) -> np.ndarray:
    if key not in data:
        raise InputError(source, key, f"missing; found keys {sorted(data)}")
    arr = np.asarray(data[key])
    if not np.issubdtype(arr.dtype, np.number):
        raise InputError(source, key, f"expected numbers, got dtype {arr.dtype}")
    if ndim is not None and arr.ndim != ndim:
        raise InputError(source, key, f"expected {ndim} dimensions, got shape {arr.shape}")
    if shape_tail is not None and tuple(arr.shape[arr.ndim - len(shape_tail):]) != tuple(shape_tail):
        want = "(T, " + ", ".join(map(str, shape_tail)) + ")"
        raise InputError(source, key, f"expected shape {want}, got {arr.shape}")
    if finite and arr.size and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise InputError(source, key, f"contains NaN or Inf (first at index {tuple(int(i) for i in bad)})")
    return arr


def load_imu_sequence(path) -> np.ndarray:
    """The `imu` (T, 60) float32 model input of an IN.npz."""
    data = load_npz(path)
    imu = require_array(data, "imu", path, shape_tail=(IMU_DIM,), ndim=2)
    if imu.shape[0] == 0:
        raise InputError(path, "imu", "expected at least one frame, got 0")
    return imu.astype(np.float32)


def atomic_write(path, write_fn) -> Path:
    """Call write_fn(tmp_path) then rename onto path, so a failure leaves nothing half-written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; the result is an ordinary file
    try:
        write_fn(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_npz(path, arrays: dict[str, np.ndarray]) -> Path:
    def write(tmp: Path):
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    return atomic_write(path, write)


def save_npz_deterministic(path, arrays: dict[str, np.ndarray]) -> Path:
    """Compressed .npz whose bytes depend only on the arrays (fixed zip timestamps, sorted keys),
    so regenerated golden files can be compared by hash."""
    import io as _io

    def write(tmp: Path):
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            for key in sorted(arrays):
                buffer = _io.BytesIO()
                np.lib.format.write_array(buffer, np.asarray(arrays[key]), allow_pickle=False)
                info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                archive.writestr(info, buffer.getvalue())
    return atomic_write(path, write)
