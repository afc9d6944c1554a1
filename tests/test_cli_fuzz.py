"""Every CLI entry point (each `mpx` command that takes files, and `python -m reference_runtime`) driven
with generated bad files and bad output paths, in process. For every case: the exit code is 0, 1 or 2;
no traceback; no file outside --out was created, changed or removed (the sandbox's tree is compared
before and after, by inode, size and mtime); and --out is either complete or absent.

Each case puts one bad thing in one slot of an otherwise valid command line, so the file or path under
test is the one the command must refuse (or, for a harmless path, handle)."""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mobileposer_export.cli import main as mpx_main
from mobileposer_export.defaults import DEMO_CHECKPOINT
from reference_runtime.cli import main as runtime_main
from reference_runtime.comparator.harness import MIN_VERDICT_FRAMES
from reference_runtime.errors import InputError
from test_robustness import RECORDING, SEQUENCE, run_cli

UNWRITABLE = Path("/sys/mpx-fuzz")  # read-only even for root


# ----- bad files: name -> writer(path); "missing" writes nothing -----

def _npz_member(path: Path, shape) -> None:
    member = io.BytesIO()
    np.lib.format.write_array_header_1_0(member, {"descr": "<f4", "fortran_order": False, "shape": shape})
    member.write(b"\0" * 64)
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("imu.npy", member.getvalue())


def _bytes(data: bytes):
    return lambda p: p.write_bytes(data)


GARBAGE = np.random.default_rng(13).integers(0, 256, 4096, dtype=np.uint8).tobytes()
COMMON = {
    "missing": lambda p: None,
    "empty": _bytes(b""),
    "garbage": _bytes(GARBAGE),
    "directory": lambda p: p.mkdir(),
    "under-a-file": None,  # the path names a file's child: sandbox/afile/<name>
}
NPZ = {
    **COMMON,
    "truncated-npz": lambda p: p.write_bytes(SEQUENCE.read_bytes()[:len(SEQUENCE.read_bytes()) // 2]),
    "npy-named-npz": lambda p: np.save(open(p, "wb"), np.zeros((4, 60), np.float32)),
    "header-claims-10^12-frames": lambda p: _npz_member(p, (10 ** 12, 60)),
    "object-array": lambda p: np.savez(p, imu=np.array([{"a": 1}], dtype=object)),
    "wrong-keys": lambda p: np.savez(p, acc=np.zeros((4, 60), np.float32)),
    "wrong-shape": lambda p: np.savez(p, imu=np.zeros((4, 59), np.float32)),
    "nan-everywhere": lambda p: np.savez(p, imu=np.full((4, 60), np.nan, np.float32), poses=np.full((4, 72), np.nan),
                                         trans=np.full((4, 3), np.nan), mocap_framerate=np.array(30.0)),
}
JSON = {**COMMON, "not-json": _bytes(b"{"), "json-list": _bytes(b"[1, 2]"), "json-wrong-object": _bytes(b'{"a": 1}')}
MODEL = {**COMMON, "npz-not-a-model": lambda p: np.savez(p, imu=np.zeros((4, 60), np.float32)),
         "text": _bytes(b"ir_version: 7\n")}
TOML = {**COMMON, "not-toml": _bytes(b"[[[\n"), "toml-wrong-types": _bytes(b"[accuracy]\nmixed = 3\n")}

# ----- command lines: {BAD} is the slot under test, {OUT} a fresh output path; the rest is valid -----
# (id, entry, argv, kinds, suffix of the bad file)
ART = "{SB}/export/stream_int8.onnx"
FP32 = "{SB}/export/stream_fp32.onnx"
INPUT_CASES = [
    ("export-checkpoint", mpx_main, ["export", "{BAD}", "--out", "{OUT}", "--mode", "stream", "--format", "onnx"], MODEL, ".pt"),
    ("export-skeleton", mpx_main, ["export", "{SB}/demo.pt", "--skeleton", "{BAD}", "--out", "{OUT}", "--mode", "stream",
                                   "--format", "onnx"], JSON, ".json"),
    ("export-plan", mpx_main, ["export", "{SB}/demo.pt", "--precision", "mixed", "--plan", "{BAD}", "--out", "{OUT}",
                               "--mode", "stream", "--format", "onnx"], JSON, ".json"),
    ("replay-input", mpx_main, ["replay", "{BAD}", "--artifact", ART, "--out", "{OUT}"], NPZ, ".npz"),
    ("replay-checkpoint", mpx_main, ["replay", "{SB}/seq.npz", "--checkpoint", "{BAD}", "--out", "{OUT}"], MODEL, ".pt"),
    ("replay-artifact", mpx_main, ["replay", "{SB}/seq.npz", "--artifact", "{BAD}", "--out", "{OUT}"], MODEL, ".onnx"),
    ("replay-skeleton", mpx_main, ["replay", "{SB}/seq.npz", "--skeleton", "{BAD}", "--out", "{OUT}"], JSON, ".json"),
    ("compare-a", mpx_main, ["compare", "{BAD}", ART, "--sequences", "{SB}/seq.npz"], MODEL, ".onnx"),
    ("compare-sequences", mpx_main, ["compare", FP32, ART, "--sequences", "{BAD}"], NPZ, ".npz"),
    ("compare-budget", mpx_main, ["compare", FP32, ART, "--sequences", "{SB}/seq.npz", "--budget", "{BAD}"], TOML, ".toml"),
    ("golden-verify-target", mpx_main, ["golden", "verify", "{BAD}"], MODEL, ".onnx"),
    ("golden-verify-golden", mpx_main, ["golden", "verify", ART, "--golden", "{BAD}"], COMMON, ""),
    ("bench-artifacts", mpx_main, ["bench", "--artifacts", "{BAD}", "--frames", "2", "--no-memory"], JSON, ""),
    ("inspect", mpx_main, ["inspect", "{BAD}"], MODEL, ".onnx"),
    ("quantize-source", mpx_main, ["quantize", "{BAD}", "--precision", "int8", "--out", "{OUT}"], MODEL, ".onnx"),
    ("quantize-plan", mpx_main, ["quantize", FP32, "--precision", "mixed", "--plan", "{BAD}", "--out", "{OUT}"], JSON, ".json"),
    ("quantize-budget", mpx_main, ["quantize", FP32, "--auto", "--budget", "{BAD}", "--out", "{OUT}"], TOML, ".toml"),
    ("report-artifacts", mpx_main, ["report", "--artifacts", "{BAD}", "--sequences", "{SB}/seq.npz", "--frames", "2",
                                    "--reference", "onnx", "--out", "{OUT}"], JSON, ""),
    ("report-sequences", mpx_main, ["report", "--artifacts", "{SB}/export", "--sequences", "{BAD}", "--frames", "2",
                                    "--reference", "onnx", "--out", "{OUT}"], NPZ, ".npz"),
    ("synth-imu-motion", mpx_main, ["synth-imu", "{BAD}", "--out", "{OUT}"], NPZ, ".npz"),
    ("synth-imu-skeleton", mpx_main, ["synth-imu", "{SB}/motion.npz", "--skeleton", "{BAD}", "--out", "{OUT}"], JSON, ".json"),
    ("synth-imu-smpl", mpx_main, ["synth-imu", "{SB}/motion.npz", "--smpl", "{BAD}", "--out", "{OUT}"], NPZ, ".npz"),
    ("synth-motion-skeleton", mpx_main, ["synth-motion", "--seconds", "1", "--skeleton", "{BAD}", "--out", "{OUT}"], JSON, ".json"),
    ("evaluate-checkpoint", mpx_main, ["evaluate", "--checkpoint", "{BAD}", "--modes", "stream", "--sequences", "1",
                                       "--seconds", "3", "--out", "{OUT}"], MODEL, ".pt"),
    ("train-init", mpx_main, ["train", "--init", "{BAD}", "--steps", "1", "--sequences", "1", "--seconds", "5",
                              "--out", "{OUT}"], MODEL, ".pt"),
    ("runtime-replay-input", runtime_main, ["replay", "{BAD}", "--artifact", ART, "--out", "{OUT}"], NPZ, ".npz"),
    ("runtime-replay-artifact", runtime_main, ["replay", "{SB}/seq.npz", "--artifact", "{BAD}", "--out", "{OUT}"], MODEL, ".onnx"),
    ("runtime-replay-recording", runtime_main, ["replay", "--recording", "{BAD}", "--artifact", "{SB}/export",
                                                "--out", "{OUT}"], NPZ, ".npz"),
    ("runtime-replay-calibration", runtime_main, ["replay", "--recording", "{SB}/rec.npz", "--calibration", "{BAD}",
                                                  "--artifact", "{SB}/export", "--out", "{OUT}"], JSON, ".json"),
    ("runtime-info", runtime_main, ["info", "{BAD}"], MODEL, ".onnx"),
    ("runtime-bench", runtime_main, ["bench", "--artifact", "{BAD}", "--frames", "2"], MODEL, ".onnx"),
]

# bad output paths: kind -> path (relative to the sandbox; "{IN}" is the command's own input)
OUT_KINDS = {
    "under-a-file": "{SB}/afile/out{EXT}",
    "existing-directory": "{SB}/userdir",
    "equal-to-input": "{IN}",
    "unwritable": f"{UNWRITABLE}/out{{EXT}}",
    "new-parents": "{SB}/new/a/b/out{EXT}",  # fine: created, and the output is complete
}
# (id, entry, argv with {OUT}, the input {IN} names, output extension, output kinds, whether --out is a directory)
OUT_CASES = [
    ("export", mpx_main, ["export", "{SB}/demo.pt", "--out", "{OUT}", "--mode", "stream", "--format", "onnx"],
     "{SB}/demo.pt", "", ("under-a-file", "existing-directory", "equal-to-input", "unwritable"), True),
    ("replay", mpx_main, ["replay", "{SB}/seq.npz", "--artifact", ART, "--out", "{OUT}"], "{SB}/seq.npz", ".npz",
     tuple(OUT_KINDS), False),
    ("replay-artifact-as-out", mpx_main, ["replay", "{SB}/seq.npz", "--artifact", ART, "--out", "{OUT}"], ART, ".npz",
     ("equal-to-input",), False),
    ("quantize", mpx_main, ["quantize", FP32, "--precision", "fp16", "--out", "{OUT}"], FP32, ".onnx", tuple(OUT_KINDS), False),
    # an artifact given as a file is read with its export's manifest and listed files: they are inputs too
    ("replay-manifest-as-out", mpx_main, ["replay", "{SB}/seq.npz", "--artifact", ART, "--out", "{OUT}"],
     "{SB}/export/manifest.json", ".json", ("equal-to-input",), False),
    ("runtime-replay-sibling-as-out", runtime_main, ["replay", "{SB}/seq.npz", "--artifact", ART, "--out", "{OUT}"],
     "{SB}/export/stream_fp32.ort", ".ort", ("equal-to-input",), False),
    ("quantize-manifest-as-out", mpx_main, ["quantize", FP32, "--precision", "fp16", "--out", "{OUT}"],
     "{SB}/export/manifest.json", ".json", ("equal-to-input",), False),
    ("report", mpx_main, ["report", "--artifacts", "{SB}/export", "--sequences", "{SB}/seq.npz", "--frames", "2",
                          "--reference", "onnx", "--out", "{OUT}"], "{SB}/export",
     "", ("under-a-file", "equal-to-input", "unwritable"), True),
    ("synth-imu", mpx_main, ["synth-imu", "{SB}/motion.npz", "--out", "{OUT}"], "{SB}/motion.npz", ".npz", tuple(OUT_KINDS), False),
    ("synth-motion", mpx_main, ["synth-motion", "--seconds", "1", "--out", "{OUT}"], "{SB}/seq.npz", ".npz",
     ("under-a-file", "existing-directory", "unwritable", "new-parents"), False),
    ("synth-motion-skeleton-out", mpx_main, ["synth-motion", "--seconds", "1", "--skeleton", "{SB}/skel.json",
                                             "--out", "{SB}/m.npz", "--skeleton-out", "{OUT}"], "{SB}/skel.json", ".json",
     ("under-a-file", "existing-directory", "equal-to-input", "unwritable"), False),
    ("bench-json", mpx_main, ["bench", "--artifacts", "{SB}/export", "--frames", "2", "--no-memory", "--json", "{OUT}"],
     "{SB}/export/manifest.json", ".json", ("under-a-file", "existing-directory", "equal-to-input", "unwritable"), False),
    ("runtime-replay", runtime_main, ["replay", "{SB}/seq.npz", "--artifact", ART, "--out", "{OUT}"], "{SB}/seq.npz",
     ".npz", tuple(OUT_KINDS), False),
    ("runtime-replay-artifact-as-out", runtime_main, ["replay", "{SB}/seq.npz", "--artifact", ART, "--out", "{OUT}"], ART,
     ".npz", ("equal-to-input",), False),
    ("runtime-save-input", runtime_main, ["replay", "--recording", "{SB}/rec.npz", "--artifact", "{SB}/export", "--out",
                                          "{SB}/r.npz", "--save-input", "{OUT}"], "{SB}/rec.npz", ".npz",
     ("under-a-file", "existing-directory", "equal-to-input", "unwritable"), False),
]


# ----- the sandbox -----

@pytest.fixture(scope="session")
def resources(tmp_path_factory) -> Path:
    if not DEMO_CHECKPOINT.is_file() or not SEQUENCE.is_file() or not RECORDING.is_file():
        pytest.skip("the demo checkpoint or the golden sequences are missing")
    return build_resources(tmp_path_factory.mktemp("fuzz-resources"))


def build_resources(root: Path) -> Path:
    """Valid inputs for every command: a short sequence, a motion, a skeleton, a recording, the demo
    checkpoint and a small export."""
    from mobileposer_export.defaults import resolve_checkpoint, resolve_skeleton_for
    from mobileposer_export.export.pipeline import export_artifacts
    from reference_runtime.body.skeleton import default_skeleton

    with np.load(SEQUENCE) as data:
        np.savez(root / "seq.npz", **{k: data[k][:MIN_VERDICT_FRAMES] if data[k].ndim and k != "seed" else data[k] for k in data.files})
    assert run_cli(["synth-motion", "--seconds", "1", "--out", root / "motion.npz"])[0] == 0
    (root / "skel.json").write_text(json.dumps(default_skeleton().to_dict()))
    os.link(RECORDING, root / "rec.npz")
    os.link(DEMO_CHECKPOINT, root / "demo.pt")
    checkpoint = resolve_checkpoint(DEMO_CHECKPOINT)
    export_artifacts(checkpoint, resolve_skeleton_for(checkpoint), root / "export", modes=("stream",), formats=("onnx",),
                     precisions=("fp32", "int8"), progress=False)
    return root


def make_sandbox(resources: Path, sandbox: Path) -> Path:
    """Hard links of the resources (cheap; any write through them shows in the snapshot), a file to put
    paths under, and a user's directory with a file in it."""
    sandbox.mkdir()
    for item in resources.rglob("*"):
        target = sandbox / item.relative_to(resources)
        if item.is_dir():
            target.mkdir()
        else:
            os.link(item, target)
    (sandbox / "afile").write_text("a file, not a directory\n")
    (sandbox / "userdir").mkdir()
    (sandbox / "userdir" / "precious.txt").write_text("the user's\n")
    return sandbox


def snapshot(root: Path) -> dict[str, tuple]:
    """Every path under root -> (inode, size, mtime): a write, replacement or removal changes it."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        out[p.relative_to(root).as_posix()] = (st.st_ino, st.st_size if p.is_file() else 0, st.st_mtime_ns if p.is_file() else 0)
    return out


def complete(out: Path, directory: bool) -> bool:
    """A finished output: an export or report directory with its index, or a readable file."""
    if directory:
        if (out / "manifest.json").is_file():
            from reference_runtime.artifacts.manifest import load_manifest
            try:
                load_manifest(out).verify_all()
            except InputError:
                return False
            return True
        return (out / "report.html").is_file() and (out / "report.json").is_file()
    if out.suffix == ".npz":
        with np.load(out) as data:
            return len(data.files) > 0
    if out.suffix == ".json":
        json.loads(out.read_text())
        return True
    return out.stat().st_size > 0


def run_case(entry, argv: list[str]) -> tuple[int | str, str]:
    """(exit code or "traceback: ...", stderr) of one in-process call."""
    try:
        return run_cli(argv, entry)
    except BaseException as exc:  # an exception escaping the CLI is a traceback for the user
        return f"traceback: {type(exc).__name__}: {str(exc)[:120]}", ""


def check(sandbox: Path, entry, argv, out: Path | None, directory: bool) -> tuple[int | str, list[str]]:
    """Run one case: (exit code, the problems found)."""
    before = snapshot(sandbox)
    out_existed = out is not None and (out.exists() or out.is_symlink())
    code, err = run_case(entry, argv)
    problems = []
    if code not in (0, 1, 2):
        problems.append(f"exit {code}")
    if "Traceback" in err:
        problems.append("traceback on stderr")
    allowed: set[str] = set()
    if out is not None and not out_existed and out.is_relative_to(sandbox):
        if out.exists() and code != 0:
            problems.append(f"exit {code} but --out was written")
        elif out.exists() and not complete(out, directory):
            problems.append("--out incomplete")
        # the new output, and directories made for it, are the only changes allowed
        rel = out.relative_to(sandbox)
        allowed = {k for k in snapshot(sandbox) if k == rel.as_posix() or k.startswith(rel.as_posix() + "/")}
        allowed |= {p.as_posix() for p in rel.parents if p.as_posix() not in before and p != Path(".")}
    after = snapshot(sandbox)
    changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k) and k not in allowed)
    if changed:
        problems.append(f"touched outside --out: {changed[:5]}")
    return code, problems


def _fill(argv, **values) -> list[str]:
    out = []
    for a in argv:
        for key, value in values.items():
            a = a.replace("{" + key + "}", str(value))
        out.append(a)
    return out


def input_case_argvs(sandbox: Path, case) -> list[tuple[str, list[str], Path]]:
    """(kind, argv, the --out path) per bad file of one input case; the bad files are written now."""
    case_id, _, argv, kinds, suffix = case
    rows = []
    for kind, writer in kinds.items():
        name = f"bad-{case_id}-{kind}{suffix}"
        bad = sandbox / "afile" / name if kind == "under-a-file" else sandbox / name
        if writer is not None:
            writer(bad)
        out = sandbox / f"out-{case_id}-{kind}{'.npz' if 'replay' in case_id or 'synth' in case_id else ''}"
        rows.append((kind, _fill(argv, SB=sandbox, BAD=bad, OUT=out), out))
    return rows


def out_case_argvs(sandbox: Path, case) -> list[tuple[str, list[str], Path]]:
    case_id, _, argv, source, ext, kinds, _ = case
    rows = []
    for kind in kinds:
        out = Path(_fill([OUT_KINDS[kind]], SB=sandbox, IN=_fill([source], SB=sandbox)[0], EXT=ext)[0])
        rows.append((kind, _fill(argv, SB=sandbox, OUT=out), out))
    return rows


@pytest.mark.parametrize("case", INPUT_CASES, ids=[c[0] for c in INPUT_CASES])
def test_bad_input_files(resources, tmp_path, case):
    sandbox = make_sandbox(resources, tmp_path / "sandbox")
    failures = []
    for kind, argv, out in input_case_argvs(sandbox, case):  # the bad files are part of the snapshot
        _, problems = check(sandbox, case[1], argv, out, directory=case[0].startswith(("export", "report")))
        if problems:
            failures.append(f"{case[0]} / {kind}: {'; '.join(problems)}")
    assert not failures, "\n".join(failures)


@pytest.mark.parametrize("case", OUT_CASES, ids=[c[0] for c in OUT_CASES])
def test_bad_output_paths(resources, tmp_path, case):
    sandbox = make_sandbox(resources, tmp_path / "sandbox")
    failures = []
    for kind, argv, out in out_case_argvs(sandbox, case):
        code, problems = check(sandbox, case[1], argv, out, directory=case[6])
        if kind != "new-parents" and code != 2:
            problems.append(f"exit {code}, expected 2 (refused)")
        if kind == "new-parents" and code != 0:
            problems.append(f"exit {code}, expected 0 (parents are created)")
        if problems:
            failures.append(f"{case[0]} / {kind}: {'; '.join(problems)}")
    assert not failures, "\n".join(failures)


def test_every_command_prints_its_help(capsys):
    """--help of every mpx command renders (compare's once raised a rich MarkupError: its help text held
    "[/FORMAT]", which rich reads as a closing tag)."""
    from mobileposer_export.cli import app, main

    names = [c.name or c.callback.__name__ for c in app.registered_commands]
    names += [f"{g.name} {c.name or c.callback.__name__}" for g in app.registered_groups
              for c in g.typer_instance.registered_commands]
    assert "compare" in names and len(names) > 10
    for name in names:
        with pytest.raises(SystemExit) as exc:
            main([*name.split(), "--help"])
        assert exc.value.code in (0, None), name
        assert "Usage" in capsys.readouterr().out, name
