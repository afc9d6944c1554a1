"""The same input gives the same bytes: physics replays through the runtime CLI, three times; Core ML exports, twice.

Physics used to stop OSQP at a 5 ms wall-clock limit, so identical runs on a loaded machine fell back
on different frames (three runs gave three different hashes). numpy 2's savez already writes fixed
zip timestamps; the streamed writer keeps them fixed.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys

import numpy as np
import pytest

from reference_runtime.backends.results import split_flags

from test_runtime_support import REPO

SEQUENCES = ("walk_lw_rp_h", "run_rp_h", "box_lw_lp")  # 3 x 120 frames of the golden model inputs


@pytest.fixture(scope="module")
def long_input(tmp_path_factory):
    imu = np.concatenate([np.load(REPO / "golden" / "sequences" / f"{name}.npz")["imu"] for name in SEQUENCES])
    path = tmp_path_factory.mktemp("determinism") / "in.npz"
    np.savez(path, imu=imu)
    return path


def _replay(*args, cli="reference_runtime"):
    return subprocess.run([sys.executable, "-m", cli, "replay", *map(str, args)],
                          capture_output=True, text=True, cwd=REPO, timeout=600)


def _physics_replay_hashes(runs: int, imu, artifact, tmp_path, cli="reference_runtime") -> list[str]:
    """sha256 of each of `runs` physics replays of `imu` through `artifact`, each to its own file."""
    hashes = []
    for run in range(runs):
        out = tmp_path / f"{cli}{run}.npz"
        proc = _replay(imu, "--artifact", artifact, "--physics", "--out", out, cli=cli)
        assert proc.returncode == 0, proc.stderr
        hashes.append(hashlib.sha256(out.read_bytes()).hexdigest())
    return hashes


def test_three_physics_replays_write_identical_bytes(tmp_path, export_dir, long_input):
    hashes = _physics_replay_hashes(3, long_input, export_dir, tmp_path)
    print("\nsha256 of the three outputs:", *hashes, sep="\n  ")
    assert len(set(hashes)) == 1, hashes
    with np.load(tmp_path / "reference_runtime0.npz") as data:
        assert len(data["pose"]) == 360 >= 300
        assert not any("physics_deadline" in f for f in split_flags(data["flags"]))


def test_a_deadline_only_when_asked_and_flagged_per_frame(tmp_path, export_dir, long_input):
    out = tmp_path / "deadline.npz"
    proc = _replay(long_input, "--artifact", export_dir, "--physics", "--physics-deadline-ms", "0.000001",
                   "--out", out)
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as data:
        flags = split_flags(data["flags"])
    missed = [f for f in flags if "physics_deadline" in f]
    assert len(missed) >= len(flags) - 2          # every frame but the first (which has no QP)
    assert all("physics_fallback" in f for f in missed)
    for bad in (["--physics-deadline-ms", "5"], ["--physics", "--physics-deadline-ms", "-1"]):
        proc = _replay(long_input, "--artifact", export_dir, *bad, "--out", tmp_path / "x.npz")
        assert proc.returncode == 2 and "--physics-deadline-ms" in proc.stderr and "Traceback" not in proc.stderr
        assert not (tmp_path / "x.npz").exists()


def test_mpx_replay_physics_is_reproducible_and_flags_a_deadline(tmp_path, export_dir, long_input):
    def mpx(*args):
        return _replay(*args, cli="mobileposer_export")

    imu = np.load(long_input)["imu"][:150]
    short = tmp_path / "in.npz"
    np.savez(short, imu=imu)
    artifact = export_dir / "stream_fp32.onnx"
    hashes = _physics_replay_hashes(2, short, artifact, tmp_path, cli="mobileposer_export")
    assert hashes[0] == hashes[1]
    proc = mpx(short, "--artifact", artifact, "--physics", "--physics-deadline-ms", "0.000001", "--out", tmp_path / "d.npz")
    assert proc.returncode == 0, proc.stderr
    with np.load(tmp_path / "d.npz") as data:
        assert sum("physics_deadline" in f for f in split_flags(data["flags"])) >= len(imu) - 2
    proc = mpx(short, "--artifact", artifact, "--physics-deadline-ms", "5", "--out", tmp_path / "x.npz")
    assert proc.returncode == 2 and "--physics-deadline-ms" in proc.stderr and not (tmp_path / "x.npz").exists()


def test_two_core_ml_exports_write_identical_bytes(tmp_path, seeded_checkpoint):
    """coremltools stamps each package with random item identifiers in Manifest.json, the conversion
    date and its metadata in hash order; an export writes none of them, so two exports are byte-equal."""
    from mobileposer_export.export.pipeline import export_artifacts
    from reference_runtime.body.skeleton import default_skeleton

    trees = []
    for run in range(2):
        out = tmp_path / f"export{run}"
        export_artifacts(seeded_checkpoint, default_skeleton(), out, modes=("stream",), formats=("coreml",),
                         precisions=("fp32", "coreml-w8"), progress=False)
        trees.append({str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
                      for p in sorted(out.rglob("*")) if p.is_file()})
    assert len(trees[0]) >= 7 and trees[0] == trees[1]
    assert all("conversion_date" not in (tmp_path / "export0" / name).read_bytes().decode("latin-1")
               for name in trees[0] if name.endswith("model.mlmodel"))
