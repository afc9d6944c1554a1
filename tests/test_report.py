"""mpx report: one self-contained HTML page; its numbers match mpx compare; it renders and plays in a browser."""

from __future__ import annotations

import json
import re
import shutil
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest

from mobileposer_export.cli import main
from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR

SEQUENCES = [GOLDEN_DIR / "sequences" / f"{name}.npz" for name in ("walk_lw_rp_h", "squat_rp")]
LOOKAHEAD_ARGS = ["--lookahead", "0,4", "--eval-sequences", "1", "--eval-seconds", "4"]
CHROMIUM = next((p for p in (shutil.which("chromium"), shutil.which("chromium-browser"), shutil.which("google-chrome")) if p), None)
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (apt-get install -y chromium); "
                                                            "the browser checks of report.html need it")


def _cli(argv) -> int:
    try:
        main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


@pytest.fixture(scope="session")
def report_dir(tmp_path_factory):
    if not all(p.is_file() for p in SEQUENCES) or not DEMO_CHECKPOINT.is_file():
        pytest.skip("golden sequences or the demo checkpoint are missing")
    import torch
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("report") / "out"
    argv = ["report", "--checkpoint", str(DEMO_CHECKPOINT), "--out", str(out), "--frames", "40", "--precision", "fp32,int8",
            "--plan", str(GOLDEN_DIR / "plans" / "demo_stream_mixed.json"), *LOOKAHEAD_ARGS]
    for p in SEQUENCES:
        argv += ["--sequences", str(p)]
    assert _cli(argv) == 0
    return out


@pytest.fixture(scope="session")
def report_html(report_dir) -> str:
    return (report_dir / "report.html").read_text(encoding="utf-8")


def _player(html: str) -> dict:
    match = re.search(r'<script type="application/json" id="player-data">(.*?)</script>', html, re.S)
    assert match, "no embedded player data"
    return json.loads(match.group(1))


def test_a_report_verdict_needs_an_accuracy_budget_and_never_judges_the_reference(report_dir, tmp_path, capsys):
    """--reference onnx made the fp32 artifact its own reference (0.000 deg, pass), and a budget file without
    accuracy sections passed every row on latency alone: --check exited 0. Now the reference row is not
    judged, a row without an accuracy verdict has not passed, and --check exits 1."""
    budget = tmp_path / "latency_only.toml"
    budget.write_text("[latency.frame]\nhz60_ms = 1000\n")
    out = tmp_path / "report"
    argv = ["report", "--artifacts", str(report_dir / "artifacts"), "--reference", "onnx", "--lookahead", "none",
            "--sequences", str(SEQUENCES[0]), "--sequence-frames", "30", "--frames", "10", "--budget", str(budget),
            "--check", "--json", "--out", str(out)]
    capsys.readouterr()
    assert _cli(argv) == 1
    rows = {a["name"]: a for a in json.loads(capsys.readouterr().out)["artifacts"]}
    data = json.loads((out / "report.json").read_text())
    reference = next(a for a in data["artifacts"] if a["is_reference"])
    assert reference["precision"] == "fp32" and reference["accuracy"]["budget"]["passed"] is None
    assert "reference itself" in reference["accuracy"]["budget"]["note"]
    assert all(row["passed"] is None for row in rows.values()), rows  # no accuracy section, no p99 of 10 frames


def test_a_report_never_replaces_an_export_it_did_not_write(report_dir, tmp_path):
    """Without --artifacts the report exports into OUT/artifacts with --force: an export copied there
    (not a report's) lost every file its manifest listed that this report would not write (int8 here)."""
    out = tmp_path / "report"
    shutil.copytree(report_dir / "artifacts", out / "artifacts")
    before = {p.name: p.read_bytes() for p in (out / "artifacts").iterdir()}
    assert any(name.startswith("stream_int8") for name in before)
    assert _cli(["report", "--out", str(out), "--precision", "fp32", "--lookahead", "none", "--sequences", str(SEQUENCES[0]),
                 "--frames", "10"]) == 2
    assert {p.name: p.read_bytes() for p in (out / "artifacts").iterdir()} == before


def test_report_is_one_self_contained_file(report_dir, report_html):
    assert (report_dir / "artifacts" / "manifest.json").is_file()
    assert sorted(p.name for p in report_dir.iterdir()) == ["artifacts", "report.html", "report.json"]
    # nothing fetched from anywhere: no external scripts, styles, images or fonts
    assert not re.search(r'(src|href)\s*=\s*["\']?(https?:|//)', report_html, re.I)
    assert "<link" not in report_html and "@import" not in report_html and "url(" not in report_html
    for marker in ('id="summary"', "<svg", '<canvas id="player"', '<span id="frame">', "Model card", "16.67 ms"):
        assert marker in report_html
    assert report_html.count('class="budget"') == 6  # the frame budget line on every latency histogram


def test_summary_matches_mpx_compare(report_dir):
    """The report's drift figures are exactly what `mpx compare` computes on its own for the same inputs."""
    from mobileposer_export.validation.compare import compare

    data = json.loads((report_dir / "report.json").read_text())
    names = [a["name"] for a in data["artifacts"]]
    assert names == ["onnx-fp32-stream", "onnx-int8-stream", "onnx-mixed-stream"]
    int8 = next(a for a in data["artifacts"] if a["precision"] == "int8")
    independent = compare(f"torch:{DEMO_CHECKPOINT}", int8["path"], SEQUENCES)
    for key in ("mean_angle_deg", "p99_angle_deg", "mpjpe_diff_cm", "tran_drift_cm_per_10s", "contact_agreement"):
        assert int8["accuracy"]["overall"][key] == pytest.approx(independent["overall"][key], rel=1e-9, abs=1e-12), key
    checks = {c["metric"]: c for c in int8["accuracy"]["budget"]["checks"]}
    assert int8["accuracy"]["budget"]["section"] == "accuracy.int8"
    assert checks["mean_angle_deg"]["measured"] == pytest.approx(independent["overall"]["mean_angle_deg"])
    fp32 = next(a for a in data["artifacts"] if a["precision"] == "fp32")
    assert fp32["accuracy"]["tensor"]["pose"]["max_abs"] < 1e-4  # the fp32 export is the torch computation
    assert fp32["bytes"] == (Path(fp32["path"])).stat().st_size
    assert data["frame_budget_ms"] == pytest.approx(1000 / 60, abs=0.005)  # 60 Hz, rounded to 0.01 ms
    for a in data["artifacts"]:
        lat = a["latency"]
        assert 0 < lat["total"]["p50_ms"] <= lat["total"]["p99_ms"]


def test_lookahead_table_is_mpx_evaluate_next_to_the_latency(report_dir, report_html):
    """Incremental at each asked lookahead beside stream: accuracy against ground truth exactly as
    `mpx evaluate` reports it for the same held-out sequences, beside the ONNX graph's measured latency."""
    import io
    from contextlib import redirect_stdout

    table = json.loads((report_dir / "report.json").read_text())["lookahead"]
    rows = {r["config"]: r for r in table["rows"]}
    assert list(rows) == ["stream", "incremental_L0", "incremental_L4"]
    assert [rows[c]["lookahead"] for c in rows] == [4, 0, 4]
    for r in rows.values():
        assert r["onnx_fp32"]["p50_ms"] > 0 and r["delay_ms"] == pytest.approx(r["lookahead_ms"] + r["onnx_fp32"]["p50_ms"])
    assert rows["incremental_L4"]["multiply_adds"] * 5 < rows["stream"]["multiply_adds"]
    assert 'id="lookahead"' in report_html and "incremental_L0" in report_html
    out = io.StringIO()
    with redirect_stdout(out):
        assert _cli(["evaluate", "--checkpoint", str(DEMO_CHECKPOINT), "--modes", "stream,incremental",
                     "--lookahead", "0,4", "--sequences", "1", "--seconds", "4", "--json"]) == 0
    evaluated = json.loads(out.getvalue())
    for config, r in rows.items():
        for n, acc in r["accuracy"].items():
            for key in ("mpjpe", "tran", "contact"):
                assert acc[key] == pytest.approx(evaluated["modes"][config][n][key], rel=1e-9), (config, n, key)


def test_summary_angle_matches_an_independent_computation(report_dir):
    """The int8 mean angle, recomputed outside the project's comparison code: both models run here,
    global rotations chained by hand, geodesic angles by scipy."""
    from scipy.spatial.transform import Rotation

    from mobileposer_export.model.checkpoints import load_checkpoint
    from mobileposer_export.validation.compare import load_sequence
    from mobileposer_export.model.torch_backend import TorchReference
    from reference_runtime.constants import SMPL_PARENTS
    from reference_runtime.runner import Runner

    data = json.loads((report_dir / "report.json").read_text())
    int8 = next(a for a in data["artifacts"] if a["precision"] == "int8")
    runner = Runner(int8["path"], threads=1)
    checkpoint = load_checkpoint(DEMO_CHECKPOINT)
    angles = []
    for path in SEQUENCES:
        imu = load_sequence(path).imu
        reference = TorchReference(checkpoint.build_model(), runner.skeleton, "stream").run(imu)["pose"]
        quantized = runner.run(imu)["pose"]
        for local_a, local_b in zip(reference.astype(np.float64), quantized.astype(np.float64)):
            world_a, world_b = [None] * 24, [None] * 24
            for j, parent in enumerate(SMPL_PARENTS):
                world_a[j] = local_a[j] if parent < 0 else world_a[parent] @ local_a[j]
                world_b[j] = local_b[j] if parent < 0 else world_b[parent] @ local_b[j]
            relative = np.einsum("jki,jkl->jil", np.array(world_a), np.array(world_b))
            angles.append(np.degrees(Rotation.from_matrix(relative).magnitude()))
    independent = float(np.mean(angles))
    assert int8["accuracy"]["overall"]["mean_angle_deg"] == pytest.approx(independent, rel=1e-3)


def test_player_figures_keep_the_skeletons_bone_lengths(report_html):
    """Every embedded figure is a rigid skeleton: each bone's length equals the rest skeleton's (to mm)."""
    from reference_runtime.body.skeleton import default_skeleton

    player = _player(report_html)
    skeleton = default_skeleton()
    parents = player["parents"]
    rest = np.asarray(skeleton.rest_joints)
    bones = np.array([np.linalg.norm(rest[j] - rest[parents[j]]) for j in range(1, 24)]) * 1000
    assert [s["name"] for s in player["sequences"]] == ["walk_lw_rp_h", "squat_rp"]
    walk = player["sequences"][0]
    assert list(walk["combos"]) == ["lw_rp_h", "lw_rp", "rp_h", "rp"]  # its own devices, then the trained subsets
    figures = [walk["gt"]] + [m for s in player["sequences"] for c in s["combos"].values() for m in c["models"].values()]
    for figure in figures:
        pos = np.asarray(figure, dtype=np.float64).reshape(walk["frames"], 24, 3)
        lengths = np.linalg.norm(pos[:, 1:] - pos[:, parents[1:]], axis=-1)
        assert np.abs(lengths - bones).max() < 2.0  # integer-mm rounding of both ends
    # quantized and float figures differ somewhere (int8 moves the pose) but stay close (mm)
    models = walk["combos"]["lw_rp_h"]["models"]
    diff = np.abs(np.asarray(models["onnx-int8-stream"]) - np.asarray(models["onnx-fp32-stream"]))
    assert diff.max() > 0 and np.median(diff) < 100


def _png_pixels(path: Path) -> np.ndarray:
    """(H, W, C) uint8 pixels of an 8-bit PNG, decoded with zlib (PIL is not a dependency)."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    pos, idat, header = 8, [], None
    while pos < len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        chunk = data[pos + 8:pos + 8 + length]
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", chunk)
        elif kind == b"IDAT":
            idat.append(chunk)
        pos += 12 + length
    width, height, depth, colour = header[:4]
    assert depth == 8 and colour in (2, 6), f"unexpected PNG format (depth {depth}, colour type {colour})"
    channels = 3 if colour == 2 else 4
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), dtype=np.uint8).reshape(height, 1 + width * channels)
    out = np.zeros((height, width * channels), dtype=np.int32)
    prev = np.zeros(width * channels, dtype=np.int32)
    for y in range(height):
        kind, row = raw[y, 0], raw[y, 1:].astype(np.int32)
        if kind == 0:
            cur = row
        elif kind == 2:
            cur = (row + prev) & 0xFF
        else:  # Sub, Average, Paeth depend on the pixel to the left: byte by byte
            cur = np.zeros_like(row)
            for i in range(len(row)):
                left = cur[i - channels] if i >= channels else 0
                up, corner = prev[i], (prev[i - channels] if i >= channels else 0)
                if kind == 1:
                    pred = left
                elif kind == 3:
                    pred = (left + up) // 2
                else:
                    p = left + up - corner
                    pa, pb, pc = abs(p - left), abs(p - up), abs(p - corner)
                    pred = left if pa <= pb and pa <= pc else (up if pb <= pc else corner)
                cur[i] = (row[i] + pred) & 0xFF
        out[y], prev = cur, cur
    return out.reshape(height, width, channels).astype(np.uint8)


def _chromium(tmp_path: Path, url: str, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / f"profile-{len(list(tmp_path.iterdir()))}"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={profile}", "--window-size=1400,1000", *args, url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@needs_chromium
def test_report_renders_in_a_browser(report_dir, tmp_path):
    url = (report_dir / "report.html").resolve().as_uri()
    shots = []
    for budget in (500, 2500):
        shot = tmp_path / f"shot-{budget}.png"
        proc = _chromium(tmp_path, url, f"--screenshot={shot}", f"--virtual-time-budget={budget}")
        assert shot.is_file(), proc.stderr[-2000:]
        shots.append(shot)
    pixels = _png_pixels(shots[0])
    assert pixels.shape[:2] == (1000, 1400)
    grey = pixels[..., :3].astype(np.float64).mean(axis=-1)
    assert grey.std() > 10, "the screenshot is (nearly) blank"
    assert len(np.unique(pixels[..., :3].reshape(-1, 3), axis=0)) > 50  # text, tables, colours
    assert shots[0].read_bytes() != shots[1].read_bytes(), "the page did not change as time passed"


@needs_chromium
def test_player_advances_frames(report_dir, tmp_path):
    url = (report_dir / "report.html").resolve().as_uri()
    proc = _chromium(tmp_path, url, "--dump-dom", "--virtual-time-budget=2000")
    frame = re.search(r'<span id="frame">(\d+)</span>', proc.stdout)
    advanced = re.search(r'<canvas id="player"[^>]*data-advanced="(\d+)"', proc.stdout)
    assert frame and advanced, proc.stdout[-2000:] + proc.stderr[-2000:]
    # 2 s of virtual time at 30 fps autoplay: about 60 frames, well short of the 120-frame sequence's wrap
    assert int(frame.group(1)) > 10 and int(advanced.group(1)) > 10
    assert re.search(r'<select id="combo">.*?lw_rp_h: left_wrist, right_thigh, head', proc.stdout, re.S)
