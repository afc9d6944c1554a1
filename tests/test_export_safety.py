"""Nothing lost: mpx export writes only its own files, outputs never overwrite inputs, and an
interrupted, terminated or concurrent run leaves the disk as it found it (issue 13, items 1-4)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mobileposer_export.cli import main as mpx_main
from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR, REPO_ROOT
from reference_runtime.artifacts.manifest import load_manifest
from reference_runtime.cli import main as runtime_main
from test_robustness import assert_input_error, run_cli

SEQUENCE = GOLDEN_DIR / "sequences" / "squat_rp.npz"
FAST_EXPORT = ["--mode", "stream", "--format", "onnx", "--precision", "fp32"]
UNWRITABLE = Path("/sys/mpx-unwritable/out")  # read-only even for root, unlike a chmod-ed directory


def tree(root: Path) -> dict[str, str]:
    """relative path -> sha256 of every file under root (directories by their files)."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def user_files(root: Path) -> dict[str, str]:
    """Write the user's own files into root; returns their tree entries."""
    (root / "sub").mkdir(parents=True, exist_ok=True)
    (root / "precious.txt").write_text("the only copy\n")
    (root / "sub" / "deep.txt").write_text("also precious\n")
    return {k: v for k, v in tree(root).items() if k in ("precious.txt", "sub/deep.txt")}


@pytest.fixture(scope="module")
def demo_path():
    if not DEMO_CHECKPOINT.is_file() or not SEQUENCE.is_file():
        pytest.skip("the demo checkpoint or the golden sequences are missing")
    return DEMO_CHECKPOINT


@pytest.fixture(scope="module")
def exported(demo_path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("safety") / "export"
    code, err = run_cli(["export", demo_path, "--out", out, *FAST_EXPORT])
    assert code == 0, err
    return out


def _earlier_export(exported: Path, tmp_path: Path, link: bool) -> Path:
    """tmp_path/export holding the fixture's export: hard links, or copies for a test that edits files in place."""
    out = tmp_path / "export"
    out.mkdir()
    for f in exported.iterdir():
        if link:
            os.link(f, out / f.name)
        else:
            (out / f.name).write_bytes(f.read_bytes())
    return out


# ----- item 1: export deletes what it did not write -----

def test_export_refuses_a_directory_with_another_tools_manifest(demo_path, tmp_path):
    out = tmp_path / "webapp"
    user_files(out)
    (out / "manifest.json").write_text('{"name": "my web app"}\n')
    before = tree(out)
    code, err = run_cli(["export", demo_path, "--out", out, *FAST_EXPORT])
    assert_input_error(code, err, out)
    assert "not an mpx export" in err or "generator" in err, err
    assert tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["webapp"]  # no staging directory, no lock left


def test_export_refuses_a_non_empty_directory_without_a_manifest(demo_path, tmp_path):
    out = tmp_path / "mine"
    before = user_files(out)
    assert_input_error(*run_cli(["export", demo_path, "--out", out, *FAST_EXPORT]), out)
    assert tree(out) == before


def test_reexport_needs_force_and_replaces_only_the_earlier_exports_files(demo_path, exported, tmp_path):
    out = _earlier_export(exported, tmp_path, link=True)
    old_files = set(tree(out))
    mine = user_files(out)
    before = tree(out)
    code, err = run_cli(["export", demo_path, "--out", out, *FAST_EXPORT])
    assert_input_error(code, err, out)
    assert "--force" in err
    assert tree(out) == before
    # --force with another precision: the old export's files go, the new ones come, the user's stay
    code, err = run_cli(["export", demo_path, "--out", out, "--mode", "stream", "--format", "onnx", "--precision", "int8",
                         "--force"])
    assert code == 0, err
    after = tree(out)
    assert {k: after.get(k) for k in mine} == mine
    assert not any(name.startswith("stream_fp32") for name in after), sorted(after)
    assert {"stream_int8.onnx", "stream_int8.ort", "manifest.json"} <= set(after)
    load_manifest(out).verify_all()  # every listed file as written
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []
    assert old_files - set(after) == {n for n in old_files if n.startswith("stream_fp32")}


def test_force_refuses_a_changed_artifact_and_a_foreign_file_of_the_same_name(demo_path, exported, tmp_path):
    out = _earlier_export(exported, tmp_path, link=False)
    (out / "stream_fp32.ort").write_bytes(b"my own edited graph")  # no longer what mpx export wrote
    before = tree(out)
    code, err = run_cli(["export", demo_path, "--out", out, *FAST_EXPORT, "--force"])
    assert_input_error(code, err, out / "stream_fp32.ort")
    assert tree(out) == before
    # a file the earlier export did not write, where the new export would put one of its own
    (out / "stream_fp32.ort").write_bytes((exported / "stream_fp32.ort").read_bytes())
    (out / "stream_int8.onnx").write_text("not ours")
    before = tree(out)
    code, err = run_cli(["export", demo_path, "--out", out, "--mode", "stream", "--format", "onnx", "--precision",
                         "fp32,int8", "--force"])
    assert_input_error(code, err, out / "stream_int8.onnx")
    assert tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export"]


def test_force_never_follows_a_manifest_path_out_of_the_directory(demo_path, exported, tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("outside the export\n")
    out = tmp_path / "export"
    out.mkdir()
    manifest = json.loads((exported / "manifest.json").read_text())
    digest = hashlib.sha256(victim.read_bytes()).hexdigest()
    manifest["artifacts"].append({"path": "../victim.txt", "format": "onnx", "precision": "fp32", "mode": "stream",
                                  "state": "explicit", "sha256": digest, "bytes": victim.stat().st_size})
    (out / "manifest.json").write_text(json.dumps(manifest))
    code, err = run_cli(["export", demo_path, "--out", out, *FAST_EXPORT, "--force"])
    assert_input_error(code, err, out / "manifest.json", "artifacts[")
    assert victim.read_text() == "outside the export\n"


# ----- item 2: --out equal to an input -----

def test_out_equal_to_an_input_is_refused_before_anything_runs(exported, tmp_path):
    seq = tmp_path / "in.npz"
    seq.write_bytes(SEQUENCE.read_bytes())
    linked = tmp_path / "linked.npz"
    os.link(seq, linked)
    symlinked = tmp_path / "symlinked.npz"
    symlinked.symlink_to(seq)
    graph = tmp_path / "graph.onnx"
    graph.write_bytes((exported / "stream_fp32.onnx").read_bytes())
    before = tree(tmp_path)
    cases = [
        (["replay", seq, "--out", seq], None, seq),
        (["replay", seq, "--out", tmp_path / "." / "in.npz"], None, tmp_path / "." / "in.npz"),
        (["replay", seq, "--out", linked], None, linked),
        (["replay", seq, "--artifact", graph, "--out", graph], None, graph),
        (["replay", seq, "--artifact", graph, "--out", seq], runtime_main, seq),
        (["replay", seq, "--artifact", graph, "--out", graph], runtime_main, graph),
        (["replay", seq, "--artifact", graph, "--out", symlinked], runtime_main, symlinked),
        (["replay", seq, "--artifact", exported, "--out", exported / "stream_fp32.onnx"], runtime_main,
         exported / "stream_fp32.onnx"),
        (["synth-imu", seq, "--out", seq], None, seq),
        (["quantize", graph, "--precision", "int8", "--out", graph], None, graph),
    ]
    exported_before = tree(exported)
    for argv, entry, named in cases:
        code, err = run_cli(argv, entry or mpx_main)
        assert_input_error(code, err, named, "--out")
        assert "input" in err, err
    assert tree(tmp_path) == before
    assert tree(exported) == exported_before


def test_outputs_never_land_on_what_a_command_reads(exported, tmp_path):
    """mpx evaluate --out its own --checkpoint turned the checkpoint into JSON; an artifact given through
    a symlink escaped the export-directory guard (replay --out DIR/manifest.json, exit 0, the manifest
    made an npz), and was not checked against that manifest either."""
    checkpoint = tmp_path / "ck.pt"
    checkpoint.write_bytes(DEMO_CHECKPOINT.read_bytes())
    code, err = run_cli(["evaluate", "--checkpoint", checkpoint, "--out", checkpoint, "--modes", "stream",
                         "--sequences", "1", "--seconds", "3"])
    assert_input_error(code, err, checkpoint, "--out")
    assert checkpoint.read_bytes() == DEMO_CHECKPOINT.read_bytes()
    link = tmp_path / "elsewhere" / "model.onnx"
    link.parent.mkdir()
    link.symlink_to(exported / "stream_fp32.onnx")
    before = tree(exported)
    for entry in (mpx_main, runtime_main):
        code, err = run_cli(["replay", SEQUENCE, "--artifact", link, "--out", exported / "manifest.json"], entry)
        assert_input_error(code, err, exported / "manifest.json", "--out")
    assert tree(exported) == before
    edited = tmp_path / "edited"  # the same export with its fp32 graph changed: through the link it is caught
    edited.mkdir()
    for path in exported.iterdir():
        (edited / path.name).write_bytes(path.read_bytes())
    with open(edited / "stream_fp32.onnx", "ab") as graph:
        graph.write(b"\0")
    (tmp_path / "elsewhere" / "edited.onnx").symlink_to(edited / "stream_fp32.onnx")
    code, err = run_cli(["replay", SEQUENCE, "--artifact", tmp_path / "elsewhere" / "edited.onnx", "--out",
                         tmp_path / "o.npz"], runtime_main)
    assert code == 2 and "sha256" in err, err


def test_the_export_lock_is_never_followed_nor_a_directory(demo_path, tmp_path):
    """A symlink where the lock goes had its target overwritten with a pid (and was removed); a directory
    there raised IsADirectoryError. Both are one line, exit 2, and the target keeps its bytes."""
    victim = tmp_path / "victim.txt"
    victim.write_text("mine\n")
    (tmp_path / ".y.mpx-lock").symlink_to(victim)
    (tmp_path / ".x.mpx-lock").mkdir()
    for name in ("y", "x"):
        code, err = run_cli(["export", demo_path, "--out", tmp_path / name, "--mode", "stream", "--format", "onnx",
                             "--precision", "fp32"])
        assert_input_error(code, err, tmp_path / f".{name}.mpx-lock")
    assert victim.read_text() == "mine\n" and (tmp_path / ".y.mpx-lock").is_symlink()


def test_an_output_through_a_symlink_lands_where_it_points_and_the_link_stays(demo_path, exported, tmp_path):
    """replay --out LINK replaced the user's symlink with a regular file (its target untouched); export
    --out LINK to a directory not yet made exported for seconds, then said the directory "appeared, not
    empty"; one into a missing parent failed on its lock, telling the user to remove a file that did not
    exist. An output named through a link is written where the link points, and the link is kept."""
    (tmp_path / "old.npz").write_text("the user's earlier file\n")
    links = {"existing": ("old.npz", tmp_path / "old.npz"), "dangling": ("new.npz", tmp_path / "new.npz")}
    for name, (target, lands) in links.items():
        (tmp_path / f"{name}.npz").symlink_to(target)
        for entry, argv in ((runtime_main, ["--artifact", exported]), (mpx_main, ["--artifact", exported])):
            code, err = run_cli(["replay", SEQUENCE, *argv, "--out", tmp_path / f"{name}.npz"], entry)
            assert code == 0, err
            assert (tmp_path / f"{name}.npz").is_symlink(), name
            with np.load(lands) as written:
                assert written["pose"].shape[1:] == (24, 3, 3)
    (tmp_path / "unwritable.npz").symlink_to(UNWRITABLE / "o.npz")  # refused before the work, not after
    code, err = run_cli(["replay", SEQUENCE, "--artifact", exported, "--out", tmp_path / "unwritable.npz"], runtime_main)
    assert_input_error(code, err, tmp_path / "unwritable.npz", "--out")
    for name, target in (("to-new", tmp_path / "made"), ("to-new-parent", tmp_path / "missing" / "made")):
        (tmp_path / name).symlink_to(target, target_is_directory=True)
        code, err = run_cli(["export", demo_path, "--out", tmp_path / name, *FAST_EXPORT])
        assert code == 0, err
        assert (tmp_path / name).is_symlink()
        load_manifest(target).verify_all()
    assert not [p.name for p in tmp_path.rglob(".*")], "staging or lock files left behind"


def test_an_output_through_a_symlink_loop_is_one_line(demo_path, exported, tmp_path):
    """--out naming a link to itself, or one of two links to each other, raised RuntimeError ("Symlink
    loop") from path resolution: a traceback, exit 1."""
    (tmp_path / "self").symlink_to("self")
    (tmp_path / "a").symlink_to("b")
    (tmp_path / "b").symlink_to("a")
    for name in ("self", "a"):
        code, err = run_cli(["replay", SEQUENCE, "--artifact", exported, "--out", tmp_path / name], runtime_main)
        assert_input_error(code, err, tmp_path / name, "--out")
    code, err = run_cli(["export", demo_path, "--out", tmp_path / "self", *FAST_EXPORT])
    assert_input_error(code, err, tmp_path / "self", "--out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "self"]


def test_no_output_lands_on_a_file_of_another_export(demo_path, exported, tmp_path):
    """quantize --out OTHER/stream_int8.onnx, OTHER an export unrelated to the input, replaced a file
    that export's manifest hashes (exit 0), so OTHER no longer verified; so could replay --out
    OTHER/manifest.json. A new file beside them is fine."""
    other = _earlier_export(exported, tmp_path, link=False)
    before = tree(other)
    graph = tmp_path / "graph.onnx"
    graph.write_bytes((exported / "stream_fp32.onnx").read_bytes())
    for argv, entry, named in ((["quantize", graph, "--precision", "int8", "--out", other / "stream_fp32.onnx"], mpx_main,
                                other / "stream_fp32.onnx"),
                               (["replay", SEQUENCE, "--artifact", graph, "--out", other / "manifest.json"], runtime_main,
                                other / "manifest.json")):
        code, err = run_cli(argv, entry)
        assert_input_error(code, err, named, "--out")
    assert tree(other) == before
    code, err = run_cli(["replay", SEQUENCE, "--artifact", graph, "--out", other / "mine.npz"], runtime_main)
    assert code == 0, err
    load_manifest(other).verify_all()


# ----- item 4: output paths that cannot be written -----

@pytest.mark.parametrize("kind", ["parent-is-a-file", "is-a-directory", "unwritable"])
def test_unwritable_out_is_one_line_before_any_work(exported, tmp_path, kind):
    (tmp_path / "file").write_text("x")
    (tmp_path / "dir.npz").mkdir()
    out = {"parent-is-a-file": tmp_path / "file" / "o.npz", "is-a-directory": tmp_path / "dir.npz",
           "unwritable": UNWRITABLE / "o.npz"}[kind]
    graph = exported / "stream_fp32.onnx"
    for argv, entry in ((["replay", SEQUENCE, "--out", out], mpx_main),
                        (["replay", SEQUENCE, "--artifact", graph, "--out", out], runtime_main),
                        (["synth-motion", "--seconds", "1", "--out", out], mpx_main),
                        (["synth-imu", SEQUENCE, "--out", out], mpx_main),
                        (["quantize", graph, "--precision", "int8", "--out", out], mpx_main)):
        code, err = run_cli(argv, entry)
        assert_input_error(code, err, out, "--out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir.npz", "file"]
    assert list((tmp_path / "dir.npz").iterdir()) == [] and (tmp_path / "file").read_text() == "x"


def test_export_into_a_file_or_under_a_file_is_refused(demo_path, tmp_path):
    (tmp_path / "file").write_text("x")
    for out in (tmp_path / "file", tmp_path / "file" / "sub", UNWRITABLE):
        assert_input_error(*run_cli(["export", demo_path, "--out", out, *FAST_EXPORT]), out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"] and (tmp_path / "file").read_text() == "x"


# ----- item 3: SIGTERM and concurrent exports, with real processes -----

def _mpx(*argv) -> list[str]:
    return [sys.executable, "-m", "mobileposer_export", *map(str, argv)]


def _wait_for(predicate, proc, timeout=120.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.02)
    return False


def _export_under_way(demo_path, tmp_path) -> subprocess.Popen:
    """A slow export into tmp_path/export, returned once its staging directory (and lock) exists."""
    proc = subprocess.Popen(_mpx("export", demo_path, "--out", tmp_path / "export", "--mode", "stream,compat",
                                 "--format", "onnx", "--precision", "fp32,int8"), cwd=REPO_ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        staged = lambda: any(p.name.startswith(".export.export-") for p in tmp_path.iterdir())  # noqa: E731
        assert _wait_for(staged, proc), f"no staging directory appeared: {proc.communicate()}"
    except BaseException:
        proc.kill()
        raise
    return proc


def test_sigterm_during_export_removes_its_staging_directory(demo_path, tmp_path):
    proc = _export_under_way(demo_path, tmp_path)
    try:
        time.sleep(1.0)  # let it write into the staging directory
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 143, err
    assert "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == [], sorted(p.name for p in tmp_path.iterdir())


def _second_export_while_the_first_runs(demo_path, tmp_path, out) -> tuple[subprocess.Popen, subprocess.CompletedProcess]:
    """A slow export into tmp_path/export and, while it runs, a fast one into `out`; both finished, the
    first checked to have succeeded and to have been running when the second asked for the lock."""
    first = _export_under_way(demo_path, tmp_path)
    try:
        second = subprocess.run(_mpx("export", demo_path, "--out", out, *FAST_EXPORT), cwd=REPO_ROOT,
                                capture_output=True, text=True, timeout=300)
        first_running = first.poll() is None
        _, first_err = first.communicate(timeout=600)
    finally:
        first.kill()
    assert first_running, "the first export finished before the second asked for the lock; the test proves nothing"
    assert first.returncode == 0, first_err
    return first, second


def test_a_second_export_into_the_same_directory_is_refused_naming_the_first(demo_path, tmp_path):
    out = tmp_path / "export"
    first, second = _second_export_while_the_first_runs(demo_path, tmp_path, out)
    assert second.returncode == 2, second.stderr
    assert f"pid {first.pid}" in second.stderr and str(out) in second.stderr, second.stderr
    assert "Traceback" not in second.stderr
    load_manifest(out).verify_all()  # every listed file as written
    assert len(json.loads((out / "manifest.json").read_text())["artifacts"]) == 8
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export"]  # the lock file is gone too


# ----- item 4: Ctrl-C and SIGTERM in the torch-free runtime -----

@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_runtime_interrupted_exits_cleanly(exported, tmp_path, sig, code):
    long = tmp_path / "long.npz"
    with np.load(SEQUENCE) as data:
        np.savez(long, imu=np.tile(data["imu"], (500, 1)))  # 60,000 frames: still running when signalled
    out = tmp_path / "o.npz"
    # Ctrl-C as a terminal delivers it: a suite started in the background (`make test &`) passes its
    # children SIGINT ignored, and Python then never raises KeyboardInterrupt
    proc = subprocess.Popen([sys.executable, "-m", "reference_runtime", "replay", str(long), "--artifact",
                             str(exported / "stream_fp32.onnx"), "--out", str(out)], cwd=REPO_ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        time.sleep(6.0)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == code, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.npz"]


def test_quantize_never_replaces_a_directory_that_is_not_an_mlpackage(demo_path, tmp_path):
    """`--out DIR` for a Core ML compression used to rmtree DIR (and then fail): the user's files gone."""
    source = tmp_path / "coreml"
    assert run_cli(["export", demo_path, "--out", source, "--mode", "stream", "--format", "coreml"])[0] == 0
    victim = tmp_path / "victim"
    mine = user_files(victim)
    code, err = run_cli(["quantize", source / "stream_fp32_ios17.mlpackage", "--precision", "coreml-w8", "--out", victim])
    assert_input_error(code, err, victim, "--out")
    assert tree(victim) == mine
    assert sorted(p.name for p in tmp_path.iterdir()) == ["coreml", "victim"]


def test_force_replaces_only_files_named_as_an_export_names_them(demo_path, exported, tmp_path):
    """A manifest edited to list a user's files with their real digests let --force delete them (the
    listing was the only proof the export wrote them); a name mpx export never gives is refused."""
    out = _earlier_export(exported, tmp_path, link=True)
    (out / "notes.txt").write_text("my notes\n")
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["artifacts"].append({"path": "notes.txt", "format": "onnx", "precision": "fp32", "mode": "stream",
                                  "state": "explicit", "sha256": hashlib.sha256(b"my notes\n").hexdigest(), "bytes": 9})
    (out / "manifest.json").write_text(json.dumps(manifest))
    before = tree(out)
    code, err = run_cli(["export", demo_path, "--out", out, *FAST_EXPORT, "--force"])
    assert_input_error(code, err, out / "manifest.json", "artifacts[")
    assert "notes.txt" in err
    assert tree(out) == before


def test_a_second_export_through_a_symlink_meets_the_same_lock(demo_path, tmp_path):
    """The lock was named after the path given: an export through a symlink to the directory ran beside
    the first and left a manifest of one with files of the other."""
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "export", target_is_directory=True)
    first, second = _second_export_while_the_first_runs(demo_path, tmp_path, link)
    assert second.returncode == 2 and f"pid {first.pid}" in second.stderr, second.stderr
    load_manifest(tmp_path / "export").verify_all()


def test_no_output_lands_inside_a_listed_package_of_an_export(exported, seeded_coreml_export, tmp_path):
    """replay --out EXPORT/x.mlpackage/Data/.../weight.bin replaced the package's weights (exit 0; the export
    no longer verified), and a new file inside a listed package was added to it: a package is one listed
    artifact, hashed whole."""
    import shutil

    other = tmp_path / "other"
    shutil.copytree(seeded_coreml_export, other)
    package = sorted(other.glob("*.mlpackage"))[0]
    before = tree(other)
    for out in (package / "Data" / "com.apple.CoreML" / "weights" / "weight.bin", package / "Data" / "out.npz"):
        code, err = run_cli(["replay", SEQUENCE, "--artifact", exported / "stream_fp32.onnx", "--out", out], runtime_main)
        assert_input_error(code, err, out, "--out")
    assert tree(other) == before
    load_manifest(other).verify_all()


def _user_package(root: Path) -> Path:
    package = root / "mine.mlpackage"
    (package / "Data").mkdir(parents=True)
    (package / "Manifest.json").write_text('{"rootModelIdentifier": "x"}\n')
    (package / "Data" / "precious.txt").write_text("hi\n")
    return package


def test_quantize_replaces_only_a_package_it_wrote(seeded_coreml_export, tmp_path):
    """quantize --out PACKAGE replaced any directory named .mlpackage holding a Manifest.json, the user's files
    in it deleted (exit 0); also a package of ours that a user had put a file into."""
    import shutil

    source = next(seeded_coreml_export.glob("stream_fp32_ios17.mlpackage"))
    ours = tmp_path / "ours.mlpackage"
    shutil.copytree(source, ours)
    (ours / "Data" / "notes.txt").write_text("mine\n")
    for out in (_user_package(tmp_path), ours):
        before = tree(out)
        code, err = run_cli(["quantize", source, "--precision", "coreml-w8", "--out", out], mpx_main)
        assert_input_error(code, err, out, "--out")
        assert tree(out) == before
    (ours / "Data" / "notes.txt").unlink()  # now only what the exporter wrote: replaced
    code, err = run_cli(["quantize", source, "--precision", "coreml-w8", "--out", ours], mpx_main)
    assert code == 0, err
    assert (ours / "Manifest.json").is_file()


def test_golden_generate_writes_only_where_it_wrote_before(tmp_path):
    """golden generate --out DIR overwrote a user's sequences/walk_rp.npz in a non-empty directory and, after
    6.5 minutes, failed for want of DIR/budgets.toml, leaving 78 files behind. Both are checked first."""
    out = tmp_path / "user"
    (out / "sequences").mkdir(parents=True)
    (out / "sequences" / "walk_rp.npz").write_bytes(b"not mine")
    (out / "notes.txt").write_text("mine\n")
    before = tree(out)
    code, err = run_cli(["golden", "generate", "--out", out], mpx_main)
    assert_input_error(code, err, out / "budgets.toml")
    (out / "budgets.toml").write_bytes((GOLDEN_DIR / "budgets.toml").read_bytes())
    before = tree(out)
    code, err = run_cli(["golden", "generate", "--out", out], mpx_main)
    assert_input_error(code, err, out / "sequences" / "walk_rp.npz")
    assert tree(out) == before
