"""One CLI vocabulary: every command that takes an artifact takes a file or an export directory
(--mode / --precision / --format pick), and every --json output has one layout."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from test_foundation import sinusoid_imu

REPO = Path(__file__).resolve().parents[1]


def run(package: str, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", package, *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, timeout=600)


def mpx(*args):
    return run("mobileposer_export", *args)


def runtime(*args):
    return run("reference_runtime", *args)


@pytest.fixture(scope="module")
def imu_npz(tmp_path_factory):
    path = tmp_path_factory.mktemp("vocabulary-input") / "in.npz"
    np.savez(path, imu=sinusoid_imu(24, seed=8, combo="lw_rp_h"))
    return path


def test_replay_of_an_export_directory_picks_the_precision_in_both_clis(demo_export, imu_npz, tmp_path):
    done = mpx("replay", imu_npz, "--artifact", demo_export, "--precision", "int8", "--out", tmp_path / "mpx.npz",
               "--json")
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert Path(summary["artifact"]).name == "stream_int8.onnx" and summary["precision"] == "int8"
    done = runtime("replay", imu_npz, "--artifact", demo_export, "--precision", "int8", "--out", tmp_path / "rt.npz",
                   "--json")
    assert done.returncode == 0, done.stderr
    assert Path(json.loads(done.stdout)["artifact"]).name == "stream_int8.onnx"
    done = runtime("replay", imu_npz, "--artifact", demo_export, "--precision", "int8", "--format", "ort",
                   "--out", tmp_path / "ort.npz", "--json")
    assert done.returncode == 0, done.stderr
    assert Path(json.loads(done.stdout)["artifact"]).name == "stream_int8.ort"
    with np.load(tmp_path / "mpx.npz") as a, np.load(tmp_path / "rt.npz") as b:
        np.testing.assert_array_equal(a["pose"], b["pose"])  # the same graph through both CLIs
    done = mpx("replay", imu_npz, "--artifact", demo_export, "--out", tmp_path / "fp32.npz")
    assert done.returncode == 0, done.stderr
    with np.load(tmp_path / "mpx.npz") as int8, np.load(tmp_path / "fp32.npz") as fp32:
        assert not np.array_equal(int8["pose"], fp32["pose"])  # --precision picked another graph


@pytest.mark.parametrize("command", ["mpx replay", "runtime replay", "mpx inspect", "runtime info", "runtime bench",
                                     "mpx golden verify", "mpx bench"])
def test_a_precision_the_directory_lacks_is_one_line_naming_manifest_and_field(command, demo_export, imu_npz, tmp_path):
    pick = ("--precision", "fp16")
    args = {"mpx replay": ("replay", imu_npz, "--artifact", demo_export, *pick, "--out", tmp_path / "o.npz"),
            "runtime replay": ("replay", imu_npz, "--artifact", demo_export, *pick, "--out", tmp_path / "o.npz"),
            "mpx inspect": ("inspect", demo_export, *pick),
            "runtime info": ("info", demo_export, *pick),
            "runtime bench": ("bench", "--artifact", demo_export, *pick, "--frames", 3),
            "mpx golden verify": ("golden", "verify", demo_export, *pick),
            "mpx bench": ("bench", "--artifacts", demo_export, *pick, "--frames", 3, "--no-memory")}[command]
    done = (runtime if command.startswith("runtime") else mpx)(*args)
    assert done.returncode == 2, done.stdout + done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert str(demo_export / "manifest.json") in lines[0] and "field 'artifacts'" in lines[0] and "'fp16'" in lines[0]
    assert not (tmp_path / "o.npz").exists()


def test_a_listed_file_of_another_precision_is_refused_naming_its_entry(demo_export):
    done = runtime("info", demo_export / "stream_fp32.onnx", "--precision", "int8")
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert "field 'artifacts[stream_fp32.onnx].precision'" in done.stderr and "'int8'" in done.stderr


JSON_COMMANDS = {
    "mpx doctor": lambda d, i, t: mpx("doctor", "--json"),
    "mpx inspect": lambda d, i, t: mpx("inspect", d, "--precision", "int8", "--json"),
    "mpx replay": lambda d, i, t: mpx("replay", i, "--artifact", d, "--out", t / "o.npz", "--json"),
    "mpx compare": lambda d, i, t: mpx("compare", d, f"{d}#int8/ort", "--sequences", i, "--json"),
    "mpx golden verify": lambda d, i, t: mpx("golden", "verify", d / "stream_fp32.onnx", "--sequences", "walk_lw_rp_h",
                                             "--json"),
    "mpx synth-motion": lambda d, i, t: mpx("synth-motion", "--kind", "walk", "--seconds", "1", "--out", t / "m.npz",
                                            "--json"),
    "mpx quantize": lambda d, i, t: mpx("quantize", d / "stream_fp32.onnx", "--precision", "fp16", "--out", t / "q.onnx",
                                        "--json"),
    "runtime replay": lambda d, i, t: runtime("replay", i, "--artifact", d, "--out", t / "o.npz", "--json"),
    "runtime info": lambda d, i, t: runtime("info", d, "--precision", "int8"),
    "runtime bench": lambda d, i, t: runtime("bench", "--artifact", d, "--frames", "3"),
}


@pytest.mark.parametrize("command", list(JSON_COMMANDS))
def test_every_json_output_parses_and_has_the_one_layout(command, demo_export, imu_npz, tmp_path):
    done = JSON_COMMANDS[command](demo_export, imu_npz, tmp_path)
    assert done.returncode == 0, done.stderr
    value = json.loads(done.stdout)
    assert isinstance(value, dict) and value
    # indent 2, keys in the order written, exactly one trailing newline
    assert done.stdout == json.dumps(value, indent=2) + "\n"


def test_long_work_reports_progress_off_a_terminal(imu_npz, tmp_path):
    """Off a terminal (a pipe, as in CI) mpx still says it is alive: a plain line per tenth of the work
    on stderr, ending at the total; stdout keeps only the result (--json parses)."""
    done = mpx("replay", imu_npz, "--out", tmp_path / "o.npz", "--json")
    assert done.returncode == 0, done.stderr
    json.loads(done.stdout)
    lines = [line for line in done.stderr.splitlines() if line.startswith("replay stream: ")]
    assert len(lines) >= 10 and lines[-1].startswith("replay stream: 24/24 "), done.stderr
