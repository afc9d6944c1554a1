"""A verdict is about the bytes the export wrote: every command that takes an export directory or a
manifest entry checks the entry's sha256 and bytes, and reads nothing outside the directory.

Real exports of the demo checkpoint, real CLI processes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR, REPO_ROOT
from test_measured_precision import card_of, consistent_card, set_card

SEQUENCE = GOLDEN_DIR / "sequences" / "squat_rp.npz"

if not (GOLDEN_DIR / "MANIFEST.json").is_file() or not DEMO_CHECKPOINT.is_file():
    pytest.skip("needs golden/MANIFEST.json and golden/checkpoints/demo.pt", allow_module_level=True)


def run(module: str, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True, text=True,
                          cwd=REPO_ROOT, timeout=900)


def assert_refused(proc: subprocess.CompletedProcess, *fragments) -> None:
    """Exit 2 with one line naming every fragment (file, field, what was wrong), no traceback."""
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.returncode == 2, f"exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    for fragment in fragments:
        assert str(fragment) in lines[0], lines[0]


def commands(export: Path, tmp: Path) -> dict[str, tuple[str, list]]:
    """Each command that takes an export directory (or an entry of its manifest), run on `export`."""
    manifest = export / "manifest.json"
    return {
        "runtime": ("reference_runtime", ["replay", SEQUENCE, "--artifact", export, "--out", tmp / "o.npz"]),
        "verify": ("mobileposer_export", ["golden", "verify", export]),
        "bench": ("mobileposer_export", ["bench", "--artifacts", export, "--frames", "2", "--no-memory"]),
        "compare": ("mobileposer_export", ["compare", f"{manifest}#stream_fp32.onnx",
                                           f"{manifest}#stream_int8.onnx", "--sequences", SEQUENCE]),
        "report": ("mobileposer_export", ["report", "--artifacts", export, "--out", tmp / "report",
                                          "--sequences", SEQUENCE, "--frames", "2", "--reference", "onnx"]),
    }


def entry_index(manifest: dict, path: str) -> int:
    return next(i for i, a in enumerate(manifest["artifacts"]) if a["path"] == path)


@pytest.fixture(scope="module")
def swapped(demo_export, tmp_path_factory):
    """The export with stream_int8.onnx copied over stream_fp32.onnx (the manifest left as written)."""
    export = tmp_path_factory.mktemp("swapped") / "export"
    shutil.copytree(demo_export, export)
    shutil.copyfile(export / "stream_int8.onnx", export / "stream_fp32.onnx")
    return export


@pytest.mark.parametrize("command", ["runtime", "verify", "bench", "compare", "report"])
def test_a_swapped_artifact_is_refused_naming_its_sha256(swapped, tmp_path, command):
    manifest = json.loads((swapped / "manifest.json").read_text())
    module, argv = commands(swapped, tmp_path)[command]
    proc = run(module, *argv)
    assert_refused(proc, swapped / "stream_fp32.onnx", "sha256",
                   f"artifacts[{entry_index(manifest, 'stream_fp32.onnx')}]")
    assert not (tmp_path / "o.npz").exists() and not (tmp_path / "report").exists()


@pytest.mark.parametrize("command", ["inspect", "runtime", "verify", "compare"])
def test_a_listed_file_given_directly_is_checked_too(swapped, demo_export, tmp_path, command):
    """An artifact in an export directory whose manifest lists it is held to that manifest."""
    def argv(artifact):
        return {"inspect": ("mobileposer_export", ["inspect", artifact]),
                "runtime": ("reference_runtime", ["replay", SEQUENCE, "--artifact", artifact, "--out", tmp_path / "o.npz"]),
                "verify": ("mobileposer_export", ["golden", "verify", artifact, "--sequences", "squat_rp"]),
                "compare": ("mobileposer_export", ["compare", demo_export / "stream_int8.onnx", artifact,
                                                   "--sequences", SEQUENCE])}[command]
    module, args = argv(demo_export / "stream_fp32.onnx")
    assert run(module, *args).returncode == 0
    (tmp_path / "o.npz").unlink(missing_ok=True)
    module, args = argv(swapped / "stream_fp32.onnx")
    assert_refused(run(module, *args), swapped / "stream_fp32.onnx", "sha256")
    assert not (tmp_path / "o.npz").exists()


def test_a_swapped_ort_twin_is_refused_too(demo_export, tmp_path):
    """An entry's bytes count as much as its hash: a longer or shorter file is named by its size."""
    export = tmp_path / "export"
    shutil.copytree(demo_export, export)
    with open(export / "stream_int8.ort", "ab") as fh:
        fh.write(b"\0")
    proc = run("mobileposer_export", "golden", "verify", export)
    assert_refused(proc, export / "stream_int8.ort", "bytes")


def _escaping_exports(demo_export: Path, root: Path) -> dict[str, Path]:
    """Export directories whose stream fp32 entry leads outside the directory, the file there intact."""
    from reference_runtime.io.files import file_sha256

    other = root / "other"
    other.mkdir()
    shutil.copyfile(demo_export / "stream_fp32.onnx", other / "x.onnx")
    manifest = json.loads((demo_export / "manifest.json").read_text())
    first = entry_index(manifest, "stream_fp32.onnx")
    exports = {}
    for name, path in (("dotdot", "../other/x.onnx"), ("absolute", "/etc/passwd"),
                       ("absolute-onnx", str(other / "x.onnx")), ("symlink", "stream_fp32.onnx")):
        export = root / name
        shutil.copytree(demo_export, export)
        edited = json.loads(json.dumps(manifest))
        edited["artifacts"][first]["path"] = path
        target = Path(path) if path.startswith("/") else export / path
        if name == "symlink":
            (export / "stream_fp32.onnx").unlink()
            os.symlink(other / "x.onnx", export / "stream_fp32.onnx")
        if target.is_file():  # the hash and size of what is there, so only the path can be wrong
            edited["artifacts"][first].update(sha256=file_sha256(target), bytes=target.stat().st_size)
        (export / "manifest.json").write_text(json.dumps(edited, indent=1))
        exports[name] = export
    return exports


@pytest.mark.parametrize("command", ["runtime", "verify"])
def test_manifest_paths_outside_the_export_directory_are_refused(demo_export, tmp_path, command):
    manifest = json.loads((demo_export / "manifest.json").read_text())
    field = f"artifacts[{entry_index(manifest, 'stream_fp32.onnx')}].path"
    for name, export in _escaping_exports(demo_export, tmp_path).items():
        module, argv = commands(export, tmp_path)[command]
        proc = run(module, *argv)
        assert_refused(proc, export / "manifest.json", field)
        assert not (tmp_path / "o.npz").exists(), name


def test_a_directory_holding_only_a_manifest_does_not_verify(demo_export, tmp_path):
    lone = tmp_path / "lone"
    lone.mkdir()
    shutil.copyfile(demo_export / "manifest.json", lone / "manifest.json")
    assert_refused(run("mobileposer_export", "golden", "verify", lone, "--json"), lone / "manifest.json")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "manifest.json").write_text('{"artifacts": []}')
    assert_refused(run("mobileposer_export", "golden", "verify", empty, "--json"), empty / "manifest.json", "artifacts")
    assert_refused(run("reference_runtime", "replay", SEQUENCE, "--artifact", empty, "--out", tmp_path / "o.npz"),
                   empty / "manifest.json", "artifacts")


def _card_edited(source: Path, out: Path, edit) -> Path:
    """`source` with its model card changed by edit(card), saved at `out`."""
    import onnx

    model = onnx.load(str(source))
    card = card_of(model)
    edit(card)
    set_card(model, card)
    onnx.save(model, str(out))
    return out


def _refusal(artifact: Path, opener=None):
    """The InputError opening `artifact` raises (the runtime's Runner unless told)."""
    from reference_runtime.errors import InputError
    from reference_runtime.runner import Runner

    with pytest.raises(InputError) as info:
        (opener or Runner)(artifact)
    return info.value


def test_every_card_reader_refuses_what_the_runtime_refuses(demo_export, tmp_path):
    """One card reader: a card the runtime rejects (60 fps where the model runs at 30) is rejected by
    the ONNX backend and the quantizer too, naming the same field."""
    from reference_runtime.backends.onnxruntime import OnnxRuntimeBackend
    from reference_runtime.runner import Runner

    forged = _card_edited(demo_export / "stream_fp32.onnx", tmp_path / "fps60.onnx", lambda card: card.update(fps=60))
    for open_artifact in (Runner, OnnxRuntimeBackend):
        assert _refusal(forged, open_artifact).field == "model_card.fps", open_artifact
    out = tmp_path / "q.onnx"
    assert_refused(run("mobileposer_export", "quantize", forged, "--precision", "int8", "--out", out), forged, "model_card.fps")
    assert not out.exists()


def test_a_floor_the_cards_skeleton_does_not_stand_on_is_refused(demo_export, tmp_path):
    """floor_y edited to 0 (the skeleton's feet 0.935 m below it) opened, exit 0, and the physics
    held the body on that floor; the exporter bakes the skeleton's own floor into the graph."""
    error = _refusal(_card_edited(demo_export / "stream_fp32.onnx", tmp_path / "floor0.onnx",
                                  lambda card: card.update(floor_y=0.0)))
    assert error.field == "model_card.floor_y" and "-0.935" in error.problem


@pytest.mark.parametrize("shape", [["x"], 5, [1.7], [0], [True]])
def test_a_card_state_shape_that_is_no_shape_is_one_line(demo_export, tmp_path, shape):
    """["x"] and 5 raised ValueError / TypeError tracebacks; [1.7] was read as 1."""
    forged = _card_edited(demo_export / "stream_int8.onnx", tmp_path / "shape.onnx",
                          lambda card: card["states"][1].update(shape=shape))
    assert _refusal(forged).field == "model_card.states[1].shape"


def test_a_card_starting_a_state_elsewhere_is_refused(demo_export, tmp_path):
    """tran_prev starting at (5, 0, 3) moved every translation 5 m, and an int8 graph so edited passed
    golden verify and compare --budget (drift measures displacement): every state starts at zeros, the
    feet at the skeleton's rest feet."""
    moved = []

    def move(card):
        moved.append(next(i for i, s in enumerate(card["states"]) if s["name"] == "tran_prev"))
        card["states"][moved[0]]["initial"] = [5.0, 0.0, 3.0]
    forged = _card_edited(demo_export / "stream_int8.onnx", tmp_path / "moved.onnx", move)
    assert _refusal(forged).field == f"model_card.states[{moved[0]}].initial"


def test_a_manifest_that_lists_a_file_twice_or_misnames_its_mode_or_format_is_refused(demo_export, tmp_path):
    """A second entry for stream_fp32.onnx claiming int8 made `golden verify --precision int8` pass the
    fp32 graph under the int8 budgets; a mode or format no artifact can have was accepted as written."""
    manifest = json.loads((demo_export / "manifest.json").read_text())
    first = entry_index(manifest, "stream_fp32.onnx")
    duplicate = dict(manifest["artifacts"][first], precision="int8")
    edits = {"twice": (lambda m: m["artifacts"].append(duplicate), f"artifacts[{len(manifest['artifacts'])}]"),
             "mode": (lambda m: m["artifacts"][first].update(mode="offline"), f"artifacts[{first}].mode"),
             "format": (lambda m: m["artifacts"][first].update(format="coreml"), f"artifacts[{first}].format")}
    for name, (edit, field) in edits.items():
        export = tmp_path / name
        shutil.copytree(demo_export, export)
        edited = json.loads(json.dumps(manifest))
        edit(edited)
        (export / "manifest.json").write_text(json.dumps(edited, indent=1))
        proc = run("mobileposer_export", "golden", "verify", export, "--precision", "int8", "--sequences", "walk_rp")
        assert_refused(proc, export / "manifest.json", field)


def test_a_mode_the_card_does_not_state_is_refused_by_verify_and_bench(demo_export, tmp_path):
    """`--mode` and a manifest's mode must be the card's: an incremental graph verified with --mode
    stream, or listed as stream, passed under the other mode's name."""
    artifact = demo_export / "stream_fp32.onnx"
    proc = run("mobileposer_export", "golden", "verify", artifact, "--mode", "compat", "--sequences", "walk_rp")
    assert_refused(proc, artifact, "model_card.mode")
    proc = run("mobileposer_export", "bench", "--artifacts", artifact, "--mode", "compat", "--frames", "2", "--no-memory")
    assert_refused(proc, artifact, "compat")
    export = tmp_path / "relabelled"
    shutil.copytree(demo_export, export)
    manifest = json.loads((export / "manifest.json").read_text())
    manifest["artifacts"][entry_index(manifest, "stream_fp32.onnx")]["mode"] = "compat"
    (export / "manifest.json").write_text(json.dumps(consistent_card(manifest), indent=1))
    proc = run("mobileposer_export", "golden", "verify", export, "--mode", "compat", "--sequences", "walk_rp")
    assert_refused(proc, export / "manifest.json", "artifacts[stream_fp32.onnx].mode")


def test_a_graph_with_external_weights_is_refused(demo_export, tmp_path):
    """Weights in an external data file were read and run, unhashed (the manifest lists the .onnx):
    an edit to that file changed the outputs and nothing noticed."""
    import onnx

    artifact = tmp_path / "stream_fp32.onnx"
    onnx.save(onnx.load(str(demo_export / "stream_fp32.onnx")), str(artifact), save_as_external_data=True,
              location="weights.bin", size_threshold=1024)
    assert (tmp_path / "weights.bin").is_file()
    for module, argv in (("reference_runtime", ["replay", SEQUENCE, "--artifact", artifact, "--out", tmp_path / "o.npz"]),
                         ("mobileposer_export", ["inspect", artifact])):
        assert_refused(run(module, *argv), artifact, "external data file")


def test_unusable_manifest_paths_and_sequence_fields_are_one_line(demo_export, tmp_path):
    """A NUL byte or an over-long name in a manifest path, and an empty `combo` in a sequence file, were
    tracebacks (exit 1, the code of a failed budget)."""
    import numpy as np

    manifest = json.loads((demo_export / "manifest.json").read_text())
    first = entry_index(manifest, "stream_fp32.onnx")
    for name, path in (("nul", "stream_fp32\u0000.onnx"), ("long", "x" * 5000 + ".onnx")):
        export = tmp_path / name
        shutil.copytree(demo_export, export)
        edited = json.loads(json.dumps(manifest))
        edited["artifacts"][first]["path"] = path
        (export / "manifest.json").write_text(json.dumps(edited))
        assert_refused(run("mobileposer_export", "golden", "verify", export, "--sequences", "walk_rp"),
                       export / "manifest.json", f"artifacts[{first}].path")
    sequence = dict(np.load(SEQUENCE))
    sequence["combo"] = np.array([], dtype=str)
    bad = tmp_path / "no_combo.npz"
    np.savez(bad, **sequence)
    assert_refused(run("mobileposer_export", "compare", demo_export / "stream_fp32.onnx", demo_export / "stream_int8.onnx",
                       "--sequences", bad), bad, "combo")


def test_a_card_without_its_source_checkpoint_is_not_verified_against_the_goldens(demo_export, tmp_path):
    """With source_checkpoint_sha256 deleted from the card, golden verify skipped the check that the
    artifact is the goldens' checkpoint's (exit 0), and mpx inspect raised KeyError, a traceback."""
    forged = _card_edited(demo_export / "stream_fp32.onnx", tmp_path / "anonymous.onnx",
                          lambda card: card.pop("source_checkpoint_sha256"))
    assert_refused(run("mobileposer_export", "golden", "verify", forged, "--sequences", "walk_rp"), forged,
                   "model_card.source_checkpoint_sha256")
    shown = run("mobileposer_export", "inspect", forged)
    assert shown.returncode == 0 and "Traceback" not in shown.stderr, shown.stderr
    assert "source checkpoint sha256: not recorded" in shown.stdout


def test_a_manifest_or_card_that_misstates_a_packages_state_or_target_is_refused(seeded_coreml_export, tmp_path):
    """An iOS17 package (explicit state) listed as target ios18 with MLState passed golden verify: nothing
    read a manifest's `target` or `state`, and the runtime took the card's `mlstate` on its word."""
    from coremltools.proto import Model_pb2

    package_name = "stream_fp32_ios17.mlpackage"
    for key, value in (("target", "ios18"), ("state", "mlstate")):
        export = tmp_path / key
        shutil.copytree(seeded_coreml_export, export)
        manifest = json.loads((export / "manifest.json").read_text())
        manifest["artifacts"][entry_index(manifest, package_name)][key] = value
        (export / "manifest.json").write_text(json.dumps(manifest, indent=1))
        proc = run("reference_runtime", "replay", SEQUENCE, "--artifact", export / package_name, "--out", tmp_path / "o.npz")
        assert_refused(proc, export / "manifest.json", f"artifacts[{package_name}].{key}")
    assert not (tmp_path / "o.npz").exists()
    # the card's own word: a standalone copy whose card claims MLState over explicit state inputs
    package = tmp_path / "claims_mlstate.mlpackage"
    shutil.copytree(seeded_coreml_export / package_name, package)
    model_file = package / "Data" / "com.apple.CoreML" / "model.mlmodel"
    spec = Model_pb2.Model()
    spec.ParseFromString(model_file.read_bytes())
    card = json.loads(spec.description.metadata.userDefined["model_card"])
    card["mlstate"] = True
    spec.description.metadata.userDefined["model_card"] = json.dumps(card)
    model_file.write_bytes(spec.SerializeToString())
    proc = run("reference_runtime", "replay", SEQUENCE, "--artifact", package, "--out", tmp_path / "o.npz")
    assert_refused(proc, package, "model_card.mlstate")


def test_the_manifests_own_card_states_the_artifacts_it_lists(demo_export, tmp_path):
    """The manifest's card listed the precisions asked for (an int8 request also writes coreml-w8
    packages, which it missed), and an edit of it (precision fp16, mode incremental) passed verify."""
    manifest = json.loads((demo_export / "manifest.json").read_text())
    listed = {a["precision"] for a in manifest["artifacts"]}
    assert set(manifest["model_card"]["precision"]) == listed
    from reference_runtime.artifacts.manifest import load_manifest
    from reference_runtime.errors import InputError

    for key, value in (("precision", ["fp16"]), ("mode", ["incremental"])):
        export = tmp_path / key
        export.mkdir()
        edited = json.loads(json.dumps(manifest))
        edited["model_card"][key] = value
        (export / "manifest.json").write_text(json.dumps(edited, indent=1))
        with pytest.raises(InputError) as refused:  # the one manifest reader, which verify and every opener call
            load_manifest(export)
        assert (refused.value.file, refused.value.field) == (str(export / "manifest.json"), f"model_card.{key}")
