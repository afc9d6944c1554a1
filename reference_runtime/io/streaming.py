"""Long sequences in constant memory: arrays read from an .npz in chunks, outputs written frame by
frame, progress that shows off a terminal.

An hour at 30 fps is 108,000 frames. Holding the input, every per-frame result object and the stacked
outputs at once took 5-7 KB a frame (a 466 KB all-zero .npz of 200,000 frames grew to 1 GB RSS):
np.load inflates the compressed input whole (240 bytes a frame, 48 MB there), but most of it was
the list of results, seven small arrays a frame, and their stacked copies at the end. Here the
input is decompressed CHUNK_ROWS rows at a time, output rows are buffered CHUNK_ROWS at a time and
appended to temporary .npy files beside the output, and those are zipped into the output at the
end. Memory then grows only by the 4-byte flag index per frame.

The output .npz is deflated like np.savez_compressed, with fixed entry timestamps (as numpy 2
writes them) and sorted keys, so the same outputs give the same bytes.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

from reference_runtime.errors import InputError
from reference_runtime.io.files import atomic_write, open_npz_archive, read_npy_header, require_array

CHUNK_ROWS = 256  # rows per read and per write: 221 KB of poses; buffers stay small
COPY_BYTES = 1 << 16
ZIP_DATE = (1980, 1, 1, 0, 0, 0)


class _ClosedOnExit:
    """`with` closes it."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class NpzArray(_ClosedOnExit):
    """One array of an .npz, read without inflating it whole: shape and dtype from its .npy header,
    rows by chunks. Use as a context manager (it holds the archive open)."""

    def __init__(self, path, key: str):
        self.path, self.key = Path(path), key
        self._zip = open_npz_archive(self.path)
        names = self._zip.namelist()
        keys = sorted(n[:-4] for n in names if n.endswith(".npy"))
        if f"{key}.npy" not in names:
            self._zip.close()
            raise InputError(self.path, key, f"missing; found keys {keys}")
        info = self._zip.getinfo(f"{key}.npy")
        try:
            self._fh = self._zip.open(info)
            self.shape, fortran, self.dtype = read_npy_header(self._fh, info.file_size, self.path, key)
        except (InputError, zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
            self.close()
            if isinstance(exc, InputError):
                raise
            raise InputError(self.path, key, f"not a readable .npy array ({exc})") from None
        header_bytes = self._fh.tell()
        # rows are read straight from the member: it must hold exactly the claimed bytes
        expected = header_bytes + int(np.prod(self.shape, dtype=object)) * self.dtype.itemsize
        if expected != info.file_size:
            self.close()
            raise InputError(self.path, key, f"header says shape {self.shape} ({expected - header_bytes} bytes) but "
                                             f"the archive holds {info.file_size - header_bytes} (truncated or corrupt)")
        self._whole = bool(fortran) and len(self.shape) > 1 or not self.shape

    def close(self) -> None:
        for handle in (getattr(self, "_fh", None), getattr(self, "_zip", None)):
            if handle is not None:
                handle.close()

    def __len__(self) -> int:
        return self.shape[0] if self.shape else 1

    def chunks(self, rows: int = CHUNK_ROWS):
        """Successive arrays of up to `rows` rows, in order."""
        if self._whole:  # column-major (rows not contiguous) or 0-d: read it whole
            count = int(np.prod(self.shape, dtype=np.int64))
            data = np.frombuffer(self._fh.read(), dtype=self.dtype, count=count)
            yield data.reshape(self.shape[::-1]).T if self.shape else data.reshape(())
            return
        for start in range(0, len(self), rows):
            yield self._read(min(rows, len(self) - start))

    def read_all(self) -> np.ndarray:
        parts = list(self.chunks())
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def _read(self, rows: int) -> np.ndarray:
        row_shape = self.shape[1:]
        count = rows * int(np.prod(row_shape, dtype=np.int64))
        data = self._fh.read(count * self.dtype.itemsize)
        if len(data) != count * self.dtype.itemsize:
            raise InputError(self.path, self.key, "the archive ends early (truncated)")
        return np.frombuffer(data, dtype=self.dtype, count=count).reshape((rows, *row_shape))


def checked_chunks(array: NpzArray, shape_tail=None, ndim=None, finite=True):
    """array.chunks(), each checked by io.require_array (so its rules hold for streamed input too)."""
    for chunk in array.chunks():
        yield require_array({array.key: chunk}, array.key, array.path, shape_tail=shape_tail, ndim=ndim,
                            finite=finite)


class NpzStreamWriter(_ClosedOnExit):
    """Outputs of `frames` rows, written one row at a time; finish() zips them into `path` atomically.

    fields: key -> (row shape, dtype). String rows (e.g. flags) go through add_text, which keeps a
    table of the distinct strings and one index per row; the fixed-width array is written at the end.
    Temporary .npy files live in a hidden directory beside `path`, removed whatever happens.
    """

    def __init__(self, path, frames: int, fields: dict[str, tuple[tuple[int, ...], np.dtype]],
                 text_fields: tuple[str, ...] = ()):
        self.path = Path(path)
        self.frames = frames
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._dir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=".parts", dir=self.path.parent))
        except OSError as exc:  # before any frame is computed
            raise InputError(self.path, None, f"cannot write the output here ({exc.strerror or exc})") from None
        self._files, self._buffers, self._fill, self._rows = {}, {}, {}, {}
        try:
            for key, (shape, dtype) in fields.items():
                dtype = np.dtype(dtype)
                fh = open(self._dir / f"{key}.npy", "wb")
                self._files[key] = fh
                np.lib.format.write_array_header_1_0(
                    fh, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                         "shape": (frames, *shape)})
                self._buffers[key] = np.zeros((CHUNK_ROWS, *shape), dtype=dtype)
                self._fill[key] = 0
                self._rows[key] = 0
        except BaseException:
            self.close()
            raise
        self._text = {key: ({}, np.zeros(frames, dtype=np.uint32)) for key in text_fields}
        self._text_rows = dict.fromkeys(text_fields, 0)

    def add(self, key: str, row) -> None:
        buffer = self._buffers[key]
        buffer[self._fill[key]] = row
        self._fill[key] += 1
        self._rows[key] += 1
        if self._fill[key] == len(buffer):
            self._flush(key)

    def add_text(self, key: str, text: str) -> None:
        table, index = self._text[key]
        index[self._text_rows[key]] = table.setdefault(text, len(table))
        self._text_rows[key] += 1

    def _flush(self, key: str) -> None:
        self._files[key].write(self._buffers[key][:self._fill[key]].tobytes())
        self._fill[key] = 0

    def finish(self) -> Path:
        """Write the .npz (keys sorted, fixed timestamps) to a temporary name and rename it into place."""
        for key in self._files:
            if self._rows[key] != self.frames:
                raise RuntimeError(f"{key}: {self._rows[key]} rows written, {self.frames} declared")
            self._flush(key)
            self._files[key].close()
        for key, (table, index) in self._text.items():
            strings = list(table)
            width = max([1] + [len(s) for s in strings])
            lookup = np.array(strings or [""], dtype=f"<U{width}")
            with open(self._dir / f"{key}.npy", "wb") as fh:
                np.lib.format.write_array_header_1_0(
                    fh, {"descr": lookup.dtype.str, "fortran_order": False, "shape": (self.frames,)})
                for start in range(0, self.frames, CHUNK_ROWS):
                    fh.write(lookup[index[start:start + CHUNK_ROWS]].tobytes())

        def write(tmp: Path):
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
                for key in sorted([*self._files, *self._text]):
                    info = zipfile.ZipInfo(f"{key}.npy", date_time=ZIP_DATE)
                    info.compress_type = zipfile.ZIP_DEFLATED
                    info.external_attr = 0o644 << 16
                    with open(self._dir / f"{key}.npy", "rb") as src, archive.open(info, "w", force_zip64=True) as dst:
                        shutil.copyfileobj(src, dst, COPY_BYTES)
        return atomic_write(self.path, write)

    def close(self) -> None:
        for fh in self._files.values():
            fh.close()
        shutil.rmtree(self._dir, ignore_errors=True)


class Progress:
    """Frames done, on stderr: a rewritten line on a terminal; off one (a log, CI), a plain line at
    every tenth of the work and at least every LINE_SECONDS, so a long replay shows it is alive."""

    LINE_SECONDS = 30.0

    def __init__(self, total: int, label: str, stream=None, unit: str = "frames"):
        self.total, self.label = total, label
        self.unit = f" {unit}" if unit else ""
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self._start = self._last_line = time.monotonic()
        self._next_tenth = 1

    def update(self, done: int) -> None:
        if self.tty:
            if done % 300 == 0 or done == self.total:
                self.stream.write(f"\r{self.label}: {done}/{self.total}{self.unit}" + ("\n" if done == self.total else ""))
                self.stream.flush()
            return
        now = time.monotonic()
        tenth = done * 10 >= self._next_tenth * self.total
        if done == self.total or tenth or now - self._last_line >= self.LINE_SECONDS:
            while self._next_tenth * self.total <= done * 10:
                self._next_tenth += 1
            self._last_line = now
            self.stream.write(f"{self.label}: {done}/{self.total}{self.unit} ({100 * done / self.total:.0f}%, "
                              f"{now - self._start:.0f} s)\n")
            self.stream.flush()
