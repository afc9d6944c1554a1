"""Reading model inputs and writing outputs, with clear errors and atomic writes."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from reference_runtime.constants import IMU_DIM, MANIFEST_NAME
from reference_runtime.errors import InputError


def file_sha256(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def json_text(value) -> str:
    """The one layout of every --json output and JSON report of both CLIs: 2-space indent, keys in
    the order given, one trailing newline. (Manifests and plans keep their own, byte-stable layout.)"""
    return json.dumps(value, indent=2) + "\n"


def print_json(value) -> None:
    sys.stdout.write(json_text(value))
    sys.stdout.flush()


def existing_file(path, what: str = "file") -> Path:
    """`path` as a Path; an InputError "<what> not found" unless it names a file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, f"{what} not found")
    return path


def read_bytes(path, what: str) -> bytes:
    """A file's bytes; an unreadable file is an InputError naming `what` it was to be."""
    path = Path(path)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise InputError(path, None, f"cannot read {what} ({exc.strerror})") from None


def read_json(path, what: str):
    """A JSON file's value; an unreadable file or bad JSON is an InputError naming `what` it was to be."""
    path = Path(path)
    data = read_bytes(path, what)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(path, None, f"not valid JSON (not UTF-8 text); expected a {what}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, None, f"not valid JSON ({exc.msg} at line {exc.lineno})") from None


def load_npz(path) -> dict[str, np.ndarray]:
    """Every array of an .npz; each member's header is checked against its stored size before
    anything is allocated, so a corrupt or hostile header is refused instead of exhausting memory."""
    path = Path(path)
    archive = open_npz_archive(path)
    arrays = {}
    try:
        with archive:
            for info in archive.infolist():
                key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                with archive.open(info) as fh:
                    read_npy_header(fh, info.file_size, path, key)
                with archive.open(info) as fh:
                    arrays[key] = np.lib.format.read_array(fh, allow_pickle=False)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(path, None, f"not a readable .npz archive (truncated or corrupt? {exc})") from None
    return arrays


def open_npz_archive(path: Path) -> zipfile.ZipFile:
    """The .npz as an open zip archive; anything else is an InputError saying what it is instead."""
    if not path.exists():
        raise InputError(path, None, "file not found")
    if path.is_dir():
        raise InputError(path, None, "is a directory, expected an .npz file")
    try:
        return zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        with open(path, "rb") as fh:
            npy = fh.read(6) == b"\x93NUMPY"
        raise InputError(path, None, "not a zip/npz archive" + (" (it is a single .npy array; write it with np.savez)"
                                                                 if npy else "")) from None
    except OSError as exc:
        raise InputError(path, None, f"cannot read ({exc.strerror})") from None


_NPY_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}


def read_npy_header(fh, member_bytes: int, path, key: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran order, dtype) of an archive member's .npy header, refused when it claims more
    than the member holds (so nothing is allocated for a hostile header) or holds objects."""
    try:
        version = np.lib.format.read_magic(fh)
    except ValueError:
        raise InputError(path, key, "not a .npy array (the archive member has no numpy header)") from None
    if version not in _NPY_HEADER_READERS:
        raise InputError(path, key, f"unsupported .npy format version {version}")
    shape, fortran, dtype = _NPY_HEADER_READERS[version](fh)
    if dtype.hasobject:
        raise InputError(path, key, "holds pickled (object) data, which is never loaded; expected numbers")
    claimed = int(np.prod(shape, dtype=object)) * dtype.itemsize
    stored = member_bytes - fh.tell()
    if claimed > stored:
        raise InputError(path, key, f"header claims shape {tuple(shape)} of {dtype} ({claimed} bytes) but the archive "
                                    f"holds {stored} bytes (corrupt or truncated)")
    return tuple(shape), fortran, dtype


def require_array(data: dict, key: str, source, shape_tail=None, ndim=None, finite=True) -> np.ndarray:
    if key not in data:
        raise InputError(source, key, f"missing; found keys {sorted(data)}")
    arr = np.asarray(data[key])
    if not np.issubdtype(arr.dtype, np.number):
        raise InputError(source, key, f"expected numbers, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.complexfloating):  # a cast to float would silently drop the imaginary part
        raise InputError(source, key, f"expected real numbers, got dtype {arr.dtype}")
    if ndim is not None and arr.ndim != ndim:
        raise InputError(source, key, f"expected {ndim} dimensions, got shape {arr.shape}")
    if shape_tail is not None and tuple(arr.shape[arr.ndim - len(shape_tail):]) != tuple(shape_tail):
        want = "(T, " + ", ".join(map(str, shape_tail)) + ")"
        raise InputError(source, key, f"expected shape {want}, got {arr.shape}")
    if finite and arr.size and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise InputError(source, key, f"contains NaN or Inf (first at index {tuple(int(i) for i in bad)})")
    return arr


def load_imu_sequence(path, finite: bool = True) -> np.ndarray:
    """The `imu` (T, 60) float32 model input of an IN.npz (finite=False lets NaN/Inf through, to be held)."""
    data = load_npz(path)
    imu = require_array(data, "imu", path, shape_tail=(IMU_DIM,), ndim=2, finite=finite)
    if imu.shape[0] == 0:
        raise InputError(path, "imu", "expected at least one frame, got 0")
    with np.errstate(over="ignore"):  # a value beyond float32's range becomes Inf here: judged below
        model_input = imu.astype(np.float32)
    if finite and not np.all(np.isfinite(model_input)):
        bad = np.argwhere(~np.isfinite(model_input))[0]
        raise InputError(path, "imu", f"holds a value beyond float32's range (first at index {tuple(int(i) for i in bad)})")
    return model_input


def same_file(a, b) -> bool:
    """Whether two paths name one file: the same resolved path, or the same inode (hard links)."""
    a, b = Path(a), Path(b)
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _read_with(source: Path) -> list[Path]:
    """The directories an input's files are read from: itself when it is one, and the export directory
    (a manifest beside it) an artifact lies in, whose manifest and listed files check it (replay --out
    DIR/manifest.json of DIR/stream_int8.onnx overwrote that manifest)."""
    directories = [source] if source.is_dir() else []
    for candidate in dict.fromkeys((source, source.resolve())):  # through a symlink too
        if (candidate.parent / MANIFEST_NAME).is_file():
            directories.append(candidate.parent)
    return directories


def check_output_path(out, inputs=(), option: str = "--out", directory: bool = False) -> Path:
    """Refuse, before any work is done, an output path that is one of the inputs, lies inside an input
    directory over an existing file, or cannot be written (an ancestor is a file, no permission), where
    its symlinks point."""
    out = Path(out)
    try:
        os.stat(out)
    except OSError as exc:  # a link loop: path resolution raised RuntimeError, a traceback
        if exc.errno == errno.ELOOP:
            raise InputError(out, option, "is a symbolic link that leads back to itself") from None
    for source in inputs:
        if source is None:
            continue
        source = Path(source)
        if same_file(out, source):
            raise InputError(out, option, f"is also an input ({source}); refusing to overwrite it")
        if source.is_dir() and source.suffix == ".mlpackage" and out.resolve().is_relative_to(source.resolve()):
            raise InputError(out, option, f"lies inside the input package {source}, every file of which its manifest hashes")
        for read_from in _read_with(source):
            if out.exists() and out.resolve().is_relative_to(read_from.resolve()):
                raise InputError(out, option, f"is a file of the input {read_from}; refusing to overwrite it")
    lands = through_links(out)  # a link's target is what gets written: it must be writable
    export = _export_holding(lands)
    if export is not None:
        raise InputError(out, option, f"belongs to the export {export}, whose {MANIFEST_NAME} hashes its files; "
                                       "write elsewhere, or re-export there with mpx export --force")
    if directory:
        if lands.exists() and not lands.is_dir():
            raise InputError(out, option, "exists and is not a directory")
    elif lands.is_dir():
        raise InputError(out, option, "is a directory; expected a file path")
    ancestor = lands.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(out, option, f"cannot be created: {ancestor} is not a directory")
    try:  # an unnamed temporary file: the real test of writability, even as root, leaving nothing behind
        tempfile.TemporaryFile(dir=ancestor).close()
    except OSError as exc:
        raise InputError(out, option, f"cannot write in {ancestor} ({exc.strerror})") from None
    return out


def _export_holding(path: Path) -> Path | None:
    """The export directory whose manifest lists `path` or a package holding it (or which `path` is the
    manifest of), else None. Read lightly: a file beside it that is no export manifest lists nothing."""
    path = Path(os.path.abspath(path))
    for export in path.parents:
        member = path.relative_to(export).parts[0]  # the entry of `export` that holds path
        try:
            data = json.loads((export / MANIFEST_NAME).read_text())
        except (OSError, ValueError):  # absent, unreadable, not JSON (UnicodeDecodeError is a ValueError)
            continue
        entries = data.get("artifacts") if isinstance(data, dict) else None
        if not isinstance(entries, list):
            continue
        if member == MANIFEST_NAME or any(isinstance(e, dict) and e.get("path") == member for e in entries):
            return export
    return None


def through_links(path) -> Path:
    """Where an output named `path` lands: what its symlinks point to (made if missing), so that the
    output replaces the link's target, never the user's link itself; `path` as given when it has none."""
    path = Path(path)
    real = os.path.realpath(path)
    return Path(real) if real != os.path.abspath(path) else path


def atomic_write(path, write_fn) -> Path:
    """Call write_fn(tmp_path) then rename onto path (through its links), so a failure leaves nothing
    half-written."""
    path = check_output_path(through_links(path), option="output")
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
