"""mpx doctor: versions, CPU features, Core ML mode, and what would fail; exit 1 only for required things."""

from __future__ import annotations

import json
import sys
from importlib import metadata

from mobileposer_export.cli import main
from mobileposer_export.commands import doctor


def _run(argv, capsys) -> tuple[int, str]:
    try:
        main(argv)
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    return code, capsys.readouterr().out


def test_doctor_json_reports_installed_versions(capsys):
    import numpy
    import onnxruntime

    code, out = _run(["doctor", "--json"], capsys)
    report = json.loads(out)
    assert code == 0 and report["ok"] and report["problems"] == []
    versions = {p["distribution"]: p["version"] for p in report["required"]}
    assert versions["numpy"] == numpy.__version__
    assert versions["onnxruntime"] == onnxruntime.__version__
    assert versions["torch"] == metadata.version("torch")
    assert set(versions) >= {"torch", "onnx", "onnxruntime", "coremltools", "osqp", "numpy"}
    assert "CPUExecutionProvider" in report["onnxruntime_providers"]
    assert report["coreml_prediction"].startswith("native" if sys.platform == "darwin" else "interpreted")


def test_cpu_flags_from_cpuinfo(tmp_path):
    x86 = tmp_path / "cpuinfo-x86"
    x86.write_text("processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t\t: fpu sse4_2 avx2 fma avx512f\n\n"
                   "processor\t: 1\nmodel name\t: Test CPU 9000\nflags\t\t: fpu sse4_2 avx2 fma avx512f\n")
    info = doctor.cpu_info(x86)
    assert info["model"] == "Test CPU 9000"
    assert info["flags"]["AVX2"] and info["flags"]["AVX-512F"]
    assert info["flags"]["AVX-512 VNNI"] is False and info["flags"]["AVX-VNNI"] is False
    arm = tmp_path / "cpuinfo-arm"
    arm.write_text("processor\t: 0\nFeatures\t: fp asimd asimddp crc32\n")
    flags = doctor.cpu_info(arm)["flags"]
    assert flags["NEON (asimd)"] and flags["NEON dot product"] and not flags["AVX2"]
    unknown = doctor.cpu_info(tmp_path / "absent")["flags"]
    assert set(unknown.values()) == {None}  # not readable: unknown, not "absent"


def test_missing_required_package_fails_and_names_it(capsys, monkeypatch):
    monkeypatch.setattr(doctor, "REQUIRED", doctor.REQUIRED + (("no_such_module_mpx", "no-such-dist-mpx", "a test"),))
    code, out = _run(["doctor", "--json"], capsys)
    report = json.loads(out)
    assert code == 1 and not report["ok"]
    assert any("no-such-dist-mpx" in p for p in report["problems"])
    code, out = _run(["doctor"], capsys)
    assert code == 1 and "no-such-dist-mpx" in out and "MISSING" in out


def test_missing_chromium_is_a_note_not_a_failure(capsys, monkeypatch):
    real_which = doctor.shutil.which
    monkeypatch.setattr(doctor.shutil, "which", lambda name: None if name in doctor.CHROMIUM_NAMES else real_which(name))
    code, out = _run(["doctor", "--json"], capsys)
    report = json.loads(out)
    assert code == 0 and report["chromium"] is None
    assert any("chromium" in n for n in report["notes"])
