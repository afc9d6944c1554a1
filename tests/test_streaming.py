"""Long replays in flat memory: the runtime CLI streams its input and output.

Memory is measured with tracemalloc (numpy reports its buffers to it): it sees every array the
replay keeps, without the allocator noise of RSS, which differed by 3 MB between identical runs on
this machine. Before streaming, each frame kept about 3 KB (its FrameResult arrays, then the
stacked copies); the 1-hour RSS figure is measured by hand (see the issue's closing note).
"""

from __future__ import annotations

import tracemalloc
import zipfile

import numpy as np
import pytest

from reference_runtime.cli import main
from reference_runtime.backends.results import split_flags
from reference_runtime.runner import Runner

from test_runtime_support import REPO

SEQUENCES = ("walk_lw_rp_h", "run_rp_h", "box_lw_lp", "mixed_rw_rp", "lunge_lw_rp")
SHORT, LONG = 300, 1200
MAX_BYTES_PER_FRAME = 64   # what may grow with length: the flag index (4 bytes a frame) and slack


def _imu(frames: int) -> np.ndarray:
    source = np.concatenate([np.load(REPO / "golden" / "sequences" / f"{n}.npz")["imu"] for n in SEQUENCES])
    return np.tile(source, (int(np.ceil(frames / len(source))), 1))[:frames]


def _replay(*args) -> int:
    with pytest.raises(SystemExit) as done:
        main(["replay", *map(str, args)])
    return done.value.code


def _peak_traced_bytes(path, export_dir, out) -> int:
    tracemalloc.start()
    try:
        assert _replay(path, "--artifact", export_dir, "--out", out) == 0
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_memory_does_not_grow_with_length(tmp_path, export_dir, capsys):
    peaks = {}
    for frames in (SHORT, LONG):
        path = tmp_path / f"in{frames}.npz"
        np.savez_compressed(path, imu=_imu(frames))
        peaks[frames] = _peak_traced_bytes(path, export_dir, tmp_path / f"out{frames}.npz")
    per_frame = (peaks[LONG] - peaks[SHORT]) / (LONG - SHORT)
    print(f"\npeak traced memory {peaks}, {per_frame:.1f} bytes per extra frame")
    assert per_frame < MAX_BYTES_PER_FRAME
    # off a terminal, progress is a line per tenth of the work
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("replay stream:")]
    assert f"replay stream: {LONG // 10}/{LONG} frames (10%" in "\n".join(lines)
    assert lines[-1].startswith(f"replay stream: {LONG}/{LONG} frames (100%")
    assert len(lines) >= 20  # ten per run (more if a tenth took over 30 s)


def test_streamed_output_equals_the_runner_in_memory(tmp_path, export_dir):
    imu = _imu(700)  # more than two read/write chunks
    imu[100:103] = np.nan  # held and flagged (--nan hold), not refused
    timestamps = np.arange(len(imu)) / 30.0
    timestamps[400:] += 0.2  # a short gap: gap_filled
    path = tmp_path / "in.npz"
    np.savez(path, imu=imu, timestamps=timestamps)
    assert _replay(path, "--artifact", export_dir, "--out", tmp_path / "out.npz", "--nan", "hold") == 0
    expected = Runner(export_dir).run(imu, timestamps)
    with np.load(tmp_path / "out.npz") as data:
        assert sorted(data.files) == ["contact_logits", "flags", "frame_index", "joints", "pose", "tran"]
        for key in data.files:
            if key != "flags":
                np.testing.assert_array_equal(data[key], expected[key], err_msg=key)
        assert split_flags(data["flags"]) == split_flags(expected["flags"])
        assert any(flag.startswith("gap_filled") for f in split_flags(data["flags"]) for flag in f)
    with zipfile.ZipFile(tmp_path / "out.npz") as archive:  # fixed timestamps: same outputs, same bytes
        assert {info.date_time for info in archive.infolist()} == {(1980, 1, 1, 0, 0, 0)}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary files left


def _npz_with_header(path, shape, payload: bytes):
    header = {"descr": "<f4", "fortran_order": False, "shape": shape}
    with zipfile.ZipFile(path, "w") as archive, archive.open("imu.npy", "w") as fh:
        np.lib.format.write_array_header_1_0(fh, header)
        fh.write(payload)


def test_a_header_that_lies_is_one_line_not_a_memory_error(tmp_path, export_dir, capsys):
    _npz_with_header(tmp_path / "huge.npz", (10 ** 12, 60), np.zeros((2, 60), np.float32).tobytes())
    _npz_with_header(tmp_path / "short.npz", (20, 60), np.zeros((19, 60), np.float32).tobytes())
    for name in ("huge.npz", "short.npz"):
        capsys.readouterr()
        assert _replay(tmp_path / name, "--artifact", export_dir, "--out", tmp_path / "out.npz") == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and name in err and "'imu'" in err and "header claims shape" in err, err
        assert not (tmp_path / "out.npz").exists()
