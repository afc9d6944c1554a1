"""Malformed or truncated inputs through the real CLIs: exit 2 with one line naming the file and the
field, never a traceback, never a half-written output."""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mobileposer_export.cli import main as mpx_main
from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR, REPO_ROOT
from reference_runtime.cli import main as runtime_main

SEQUENCE = GOLDEN_DIR / "sequences" / "squat_rp.npz"
RECORDING = GOLDEN_DIR / "sequences" / "raw_walk_recording.npz"
FAST = settings(max_examples=12, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def run_cli(argv, entry=mpx_main) -> tuple[int, str]:
    """(exit code, stderr) of one in-process CLI call; any exception other than SystemExit propagates."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            entry([str(a) for a in argv])
            code = 0
        except SystemExit as exc:
            code = int(exc.code or 0)
    return code, err.getvalue()


PROGRESS_LINE = re.compile(r"^[\w .-]+: \d+/\d+( frames)? \(\d+%, \d+ s\)$")  # reference_runtime.io.streaming.Progress


def assert_input_error(code: int, stderr: str, file, field: str | None = None) -> None:
    """Exit 2 and one error line, the last; before it only progress lines of work already done."""
    assert code == 2, stderr
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    *before, error = lines or [""]
    assert error.startswith("error: ") and all(PROGRESS_LINE.match(line) for line in before), stderr
    assert str(file) in error, error
    if field is not None:
        assert f"field '{field}" in error, error
    assert "Traceback" not in stderr


def leftovers(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir()) if directory.exists() else []


def _imu_readers(export_dir: Path, imu: Path, out: Path, compare: bool = True) -> list:
    """(CLI entry, argv) of each command that reads an IMU .npz: mpx replay, runtime replay and, with
    `compare`, mpx compare; replays write o.npz / r.npz under `out`."""
    readers = [(mpx_main, ["replay", imu, "--artifact", export_dir / "stream_int8.onnx", "--out", out / "o.npz"]),
               (runtime_main, ["replay", imu, "--artifact", export_dir / "stream_int8.onnx", "--out", out / "r.npz"])]
    if compare:
        readers.insert(1, (mpx_main, ["compare", export_dir / "stream_fp32.onnx", export_dir / "stream_int8.onnx",
                                      "--sequences", imu]))
    return readers


@pytest.fixture(scope="session")
def export_dir(demo_export):
    if not SEQUENCE.is_file():
        pytest.skip("the golden sequences are missing")
    return demo_export


# ----- IMU input files -----

DTYPES = st.sampled_from(["float32", "float64", "int16", "bool", "U3"])
SHAPES = st.one_of(st.tuples(st.integers(0, 6), st.sampled_from([60, 59, 61, 0])),
                   st.tuples(st.integers(0, 80)), st.tuples(st.integers(1, 3), st.integers(1, 3), st.just(60)), st.just(()))


@st.composite
def imu_files(draw):
    shape = draw(SHAPES)
    dtype = draw(DTYPES)
    values = np.random.default_rng(draw(st.integers(0, 2 ** 16))).normal(size=shape)
    if dtype == "U3":
        arr = values.astype(str).astype("U3")
    else:
        arr = values.astype(dtype)
    if dtype.startswith("float") and arr.size and draw(st.booleans()):
        arr.reshape(-1)[draw(st.integers(0, arr.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    key = draw(st.sampled_from(["imu", "imu", "imu", "IMU", "acc"]))
    return key, arr


def valid_imu(key: str, arr: np.ndarray) -> bool:
    """The documented contract of IN.npz: key imu, (T >= 1, 60), numbers, finite."""
    return (key == "imu" and arr.ndim == 2 and arr.shape[0] >= 1 and arr.shape[1] == 60
            and np.issubdtype(arr.dtype, np.number) and bool(np.all(np.isfinite(arr))))


@FAST
@given(case=imu_files())
def test_replay_rejects_malformed_imu_files(export_dir, tmp_path, case):
    key, arr = case
    work = Path(tempfile.mkdtemp(dir=tmp_path))
    source = work / "in.npz"
    np.savez(source, **{key: arr})
    out_dir = work / "out"
    out_dir.mkdir()
    for entry, argv in _imu_readers(export_dir, source, out_dir, compare=False):
        code, err = run_cli(argv, entry)
        if valid_imu(key, arr):
            assert code == 0, err
        else:
            assert code == 2, f"{key} {arr.shape} {arr.dtype} {entry.__module__}: exit {code}"
            assert_input_error(code, err, source, None)
            assert leftovers(out_dir) == [] or code == 0
    if valid_imu(key, arr):
        with np.load(out_dir / "o.npz") as data:
            assert data["pose"].shape == (arr.shape[0], 24, 3, 3)
    else:
        assert leftovers(out_dir) == []  # nothing half-written, no temporary files


def test_truncated_npz_is_refused_by_every_reader(export_dir, tmp_path):
    data = SEQUENCE.read_bytes()
    for n in (0, 10, len(data) // 2, len(data) - 1):
        bad = tmp_path / f"trunc-{n}.npz"
        bad.write_bytes(data[:n])
        out = tmp_path / f"out-{n}"
        out.mkdir()
        for entry, argv in _imu_readers(export_dir, bad, out):
            assert_input_error(*run_cli(argv, entry), bad)
        assert leftovers(out) == []


# ----- checkpoints -----

@pytest.fixture(scope="session")
def demo_bytes():
    if not DEMO_CHECKPOINT.is_file() or not SEQUENCE.is_file():
        pytest.skip("the demo checkpoint or the golden sequences are missing")
    return DEMO_CHECKPOINT.read_bytes()


@settings(max_examples=8, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fraction=st.floats(0.0, 0.999))
def test_truncated_checkpoint_is_refused(demo_bytes, tmp_path, fraction):
    bad = tmp_path / f"trunc-{fraction:.6f}.pt"
    bad.write_bytes(demo_bytes[:int(len(demo_bytes) * fraction)])
    out = tmp_path / f"out-{fraction:.6f}"
    code, err = run_cli(["replay", SEQUENCE, "--checkpoint", bad, "--out", out / "o.npz"])
    assert_input_error(code, err, bad)
    assert not out.exists()


def test_checkpoints_of_the_wrong_layout_name_the_keys(demo_bytes, tmp_path):
    import torch

    cases = {"list.pt": ([1, 2, 3], "expected a dict"), "wrong-keys.pt": ({"a": torch.zeros(2)}, "unexpected keys: a"),
             "bad-version.pt": ({"format": "mobileposer-export", "format_version": 99, "state_dict": {}}, None)}
    for name, (obj, fragment) in cases.items():
        path = tmp_path / name
        torch.save(obj, path)
        code, err = run_cli(["export", path, "--out", tmp_path / f"exp-{name}", "--format", "onnx"])
        assert_input_error(code, err, path)
        if fragment:
            assert fragment in err
        assert not (tmp_path / f"exp-{name}").exists()
    # a pickle with a code object is refused by weights_only loading, not executed
    evil = tmp_path / "evil.pt"
    torch.save({"x": Path("/")}, evil)
    assert_input_error(*run_cli(["replay", SEQUENCE, "--checkpoint", evil, "--out", tmp_path / "o.npz"]), evil)


# ----- export manifests -----

def _copy_export(src: Path, dst: Path, manifest_text: str) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        if f.name != "manifest.json":
            os.link(f, dst / f.name)
    (dst / "manifest.json").write_text(manifest_text)
    return dst


def _manifest_mutations(manifest: dict) -> dict[str, tuple[str, str | None]]:
    """name -> (manifest text, the field the error must name)."""
    def edit(fn):
        m = json.loads(json.dumps(manifest))
        fn(m)
        return json.dumps(m)
    first = next(i for i, a in enumerate(manifest["artifacts"]) if a["path"] == "stream_fp32.onnx")
    return {
        "not-json": ("{", None),
        "a-list": ("[]", "artifacts"),
        "artifacts-a-string": ('{"artifacts": "x"}', "artifacts"),
        "entry-an-int": (edit(lambda m: m["artifacts"].__setitem__(first, 5)), f"artifacts[{first}]"),
        "path-missing": (edit(lambda m: m["artifacts"][first].pop("path")), f"artifacts[{first}].path"),
        "path-an-int": (edit(lambda m: m["artifacts"][first].__setitem__("path", 7)), f"artifacts[{first}].path"),
        "file-missing": (edit(lambda m: m["artifacts"][first].__setitem__("path", "gone.onnx")), "artifacts"),
        "sha-mismatch": (edit(lambda m: m["artifacts"][first].__setitem__("sha256", "0" * 64)), "artifacts"),
        "bytes-a-string": (edit(lambda m: m["artifacts"][first].__setitem__("bytes", "x")), f"artifacts[{first}].bytes"),
    }


def test_report_rejects_every_malformed_manifest_before_writing(export_dir, tmp_path):
    manifest = json.loads((export_dir / "manifest.json").read_text())
    for name, (text, field) in _manifest_mutations(manifest).items():
        broken = _copy_export(export_dir, tmp_path / name, text)
        out = tmp_path / f"report-{name}"
        code, err = run_cli(["report", "--artifacts", broken, "--out", out, "--sequences", SEQUENCE,
                             "--frames", "2", "--reference", "onnx"])
        assert_input_error(code, err, broken / "manifest.json", field)
        assert not out.exists(), f"{name}: report wrote {leftovers(out)}"


# structural damage the torch-free runtime, bench, golden verify and compare must refuse the same way
STRUCTURAL = ("not-json", "a-list", "artifacts-a-string", "entry-an-int", "path-missing", "path-an-int", "file-missing")
# Known failures (see the report to the lead): these commands index the manifest without checking its
# shape, so the error escapes as AttributeError / KeyError / TypeError.
MANIFEST_CASES = [(c, m)
                  for c in ("runtime", "bench", "verify", "compare") for m in STRUCTURAL
                  if (c, m) != ("runtime", "entry-an-int")]  # the runtime then runs the .ort of the same graph: fine


@pytest.mark.parametrize("command, mutation", MANIFEST_CASES)
def test_other_commands_refuse_malformed_manifests(export_dir, tmp_path, command, mutation):
    manifest = json.loads((export_dir / "manifest.json").read_text())
    text, _ = _manifest_mutations(manifest)[mutation]
    broken = _copy_export(export_dir, tmp_path / "export", text)
    argv = {"runtime": ["replay", SEQUENCE, "--artifact", broken, "--out", tmp_path / "o.npz"],
            "bench": ["bench", "--artifacts", broken, "--frames", "2", "--no-memory"],
            "verify": ["golden", "verify", broken],
            "compare": ["compare", f"{broken / 'manifest.json'}#stream_fp32.onnx", export_dir / "stream_int8.onnx",
                        "--sequences", SEQUENCE]}[command]
    code, err = run_cli(argv, runtime_main if command == "runtime" else mpx_main)
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert str(broken) in err
    assert not (tmp_path / "o.npz").exists()


# ----- artifacts -----

@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fraction=st.floats(0.0, 0.9999))
def test_truncated_artifacts_are_refused(export_dir, tmp_path, fraction):
    data = (export_dir / "stream_int8.onnx").read_bytes()
    bad = tmp_path / f"trunc-{fraction:.6f}.onnx"
    bad.write_bytes(data[:int(len(data) * fraction)])
    out = tmp_path / f"out-{fraction:.6f}.npz"
    assert_input_error(*run_cli(["inspect", bad]), bad)
    assert_input_error(*run_cli(["replay", SEQUENCE, "--artifact", bad, "--out", out], runtime_main), bad)
    assert_input_error(*run_cli(["compare", export_dir / "stream_fp32.onnx", bad, "--sequences", SEQUENCE]), bad)
    assert not out.exists()


def test_artifact_without_a_model_card_is_refused(export_dir, tmp_path):
    import onnx

    model = onnx.load(str(export_dir / "stream_int8.onnx"))
    del model.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(model, bare)
    assert_input_error(*run_cli(["inspect", bare]), bare, "model_card")
    assert_input_error(*run_cli(["replay", SEQUENCE, "--artifact", bare, "--out", tmp_path / "o.npz"], runtime_main),
                       bare, "metadata.model_card")
    empty = tmp_path / "empty.mlpackage"
    empty.mkdir()
    assert_input_error(*run_cli(["inspect", empty]), empty)


# ----- raw device recordings -----

@pytest.fixture(scope="session")
def recording():
    if not RECORDING.is_file():
        pytest.skip("no golden raw recording")
    with np.load(RECORDING) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.parametrize("name, mutate, field", [
    ("no-phone-acc", lambda d: d.pop("phone_acc"), "phone_acc"),
    ("short-acc", lambda d: d.__setitem__("phone_acc", d["phone_acc"][:10]), "phone_t"),
    ("unknown-device", lambda d: d.__setitem__("devices", np.array(["phone", "fridge", "earbuds"])), "fridge_t"),
    ("nan-quaternions", lambda d: d.__setitem__("watch_quat", np.full_like(d["watch_quat"], np.nan)), "calib_tpose"),
    ("three-samples", lambda d: [d.__setitem__(k, v[:3]) for k, v in list(d.items()) if k.endswith(("_t", "_acc", "_quat"))], None),
])
def test_malformed_recordings_are_refused(export_dir, tmp_path, recording, name, mutate, field):
    data = dict(recording)
    mutate(data)
    path = tmp_path / f"{name}.npz"
    np.savez(path, **data)
    out = tmp_path / "out.npz"
    code, err = run_cli(["replay", "--recording", path, "--artifact", export_dir / "stream_int8.onnx", "--out", out], runtime_main)
    assert_input_error(code, err, path, field)
    assert not out.exists()


# ----- the installed entry points, as a user runs them -----

def test_installed_commands_print_one_line_not_a_traceback(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, imu=np.zeros((4, 59), np.float32))
    for cmd in ([sys.executable, "-m", "mobileposer_export", "replay", str(bad), "--out", str(tmp_path / "o.npz")],
                [sys.executable, "-m", "reference_runtime", "replay", str(bad), "--artifact", str(bad), "--out", str(tmp_path / "o.npz")]):
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr and proc.stderr.strip().count("\n") == 0, proc.stderr
        assert str(bad) in proc.stderr
    assert not (tmp_path / "o.npz").exists()


def test_usage_errors_exit_2_without_a_traceback(tmp_path):
    code, err = run_cli(["replay", SEQUENCE])  # --out missing
    assert code == 2 and "Traceback" not in err


# ----- mpx report's own inputs -----

def test_report_refuses_artifacts_of_another_checkpoint_and_bad_options(export_dir, tmp_path):
    from mobileposer_export.model.checkpoints import save_checkpoint, seeded_model

    other = save_checkpoint(tmp_path / "other.pt", seeded_model(7))
    out = tmp_path / "report"
    code, err = run_cli(["report", "--checkpoint", other, "--artifacts", export_dir, "--out", out, "--sequences", SEQUENCE,
                         "--frames", "2", "--reference", "onnx"])
    assert_input_error(code, err, export_dir / "stream_fp32.onnx", "model_card.source_checkpoint_sha256")
    empty = tmp_path / "empty.npz"
    np.savez(empty, imu=np.zeros((0, 60), np.float32))
    under_a_second = tmp_path / "under_a_second.npz"  # too short for the report's verdicts
    np.savez(under_a_second, imu=np.load(SEQUENCE)["imu"][:29])
    for argv, file, field in ((["--frames", "0"], "<input>", "--frames"), (["--reference", "tflite"], "<input>", "--reference"),
                              (["--sequence-frames", "29"], "<input>", "--sequence-frames"),
                              (["--sequences", empty], empty, "imu"), (["--sequences", under_a_second], under_a_second, "imu"), (["--budget", tmp_path / "none.toml"], tmp_path / "none.toml", None)):
        code, err = run_cli(["report", "--artifacts", export_dir, "--out", out, "--reference", "onnx", *argv])
        assert_input_error(code, err, file, field)
    assert not out.exists()
    # an output name taken by a directory: refused before the work (was after it, leaving report.json)
    (out / "report.html").mkdir(parents=True)
    code, err = run_cli(["report", "--artifacts", export_dir, "--out", out, "--reference", "onnx", "--sequences", SEQUENCE,
                         "--frames", "2"])
    assert_input_error(code, err, out / "report.html", "--out")
    assert sorted(p.name for p in out.iterdir()) == ["report.html"]


# ----- messages that must say what is wrong (issue 13, items 4 and 5) -----

def _npz_with_header(path: Path, shape, payload: bytes = b"\0" * 240) -> Path:
    """An .npz whose imu member's header claims `shape` float32 but holds only `payload`."""
    import zipfile

    member = io.BytesIO()
    np.lib.format.write_array_header_1_0(member, {"descr": "<f4", "fortran_order": False, "shape": shape})
    member.write(payload)
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("imu.npy", member.getvalue())
    return path


def test_npz_header_claiming_more_than_the_file_holds_is_refused_without_allocating(export_dir, tmp_path):
    huge = _npz_with_header(tmp_path / "huge.npz", (10 ** 12, 60))
    out = tmp_path / "out"
    out.mkdir()
    for entry, argv in _imu_readers(export_dir, huge, out):
        code, err = run_cli(argv, entry)
        assert_input_error(code, err, huge, "imu")
        assert "header claims shape (1000000000000, 60)" in err, err
    assert leftovers(out) == []


def test_garbage_named_npz_is_called_not_an_archive(export_dir, tmp_path):
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(np.random.default_rng(0).integers(0, 256, 3000, dtype=np.uint8).tobytes())
    npy = tmp_path / "array.npz"
    with open(npy, "wb") as fh:
        np.save(fh, np.zeros((3, 60), np.float32))
    for bad, fragment in ((garbage, "not a zip/npz archive"), (npy, "single .npy array")):
        for entry, argv in ((mpx_main, ["replay", bad, "--out", tmp_path / "o.npz"]),
                            (runtime_main, ["replay", bad, "--artifact", export_dir / "stream_int8.onnx", "--out", tmp_path / "o.npz"])):
            code, err = run_cli(argv, entry)
            assert_input_error(code, err, bad)
            assert fragment in err and "pickled" not in err, err
    objects = tmp_path / "objects.npz"
    np.savez(objects, imu=np.array([{"a": 1}], dtype=object))
    code, err = run_cli(["replay", objects, "--out", tmp_path / "o.npz"])
    assert_input_error(code, err, objects, "imu")
    assert "pickled (object) data" in err
    assert not (tmp_path / "o.npz").exists()


def test_empty_checkpoint_says_it_is_empty(tmp_path):
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    for argv in (["replay", SEQUENCE, "--checkpoint", empty, "--out", tmp_path / "o.npz"],
                 ["export", empty, "--out", tmp_path / "exp", "--format", "onnx"]):
        code, err = run_cli(argv)
        assert_input_error(code, err, empty)
        assert "empty file" in err and not err.rstrip().endswith(":"), err
    assert leftovers(tmp_path) == ["empty.pt"]


@pytest.mark.parametrize("name, rest", [
    ("all-zero", lambda r: np.zeros_like(r)),
    ("knee-on-hip", lambda r: np.concatenate([r[:4], r[1:2], r[5:]])),
    ("upside-down", lambda r: r * np.array([1.0, -1.0, 1.0])),
])
def test_degenerate_skeleton_is_refused_at_load(tmp_path, name, rest):
    from reference_runtime.body.skeleton import default_skeleton

    base = default_skeleton()
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps({"parents": list(base.parents), "rest_joints": rest(base.rest_joints.astype(float)).tolist()}))
    for argv in (["synth-motion", "--seconds", "1", "--skeleton", path, "--out", tmp_path / "m.npz"],
                 ["export", DEMO_CHECKPOINT, "--skeleton", path, "--out", tmp_path / "exp", "--format", "onnx", "--mode", "stream"]):
        code, err = run_cli(argv)
        assert_input_error(code, err, path, "rest_joints")
    assert leftovers(tmp_path) == [path.name]
