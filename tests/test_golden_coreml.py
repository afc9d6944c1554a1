"""Golden suite, Core ML: every window package of the demo checkpoint, run by the MIL interpreter
against golden/expected and golden/budgets.toml. A file of its own so a second test worker can take it
beside test_golden.py.

The interpreter takes 25-50 ms a frame on a 2-core Zen 3, so six packages over all 13 sequences were
300 s of the suite's 2190 s of test time. The explicit-state fp32 package is judged on every sequence;
the other five, which run the same interpreter on the same programs in other forms and precisions, on
one sequence per device combination kind (three devices twice, two, one), as test_golden judges every
ONNX artifact on every sequence. On these four the five measured far inside their budgets (fp16 and
mixed 0.007 deg mean against 0.5, coreml-w8 0.043 against 1.0)."""

from __future__ import annotations

import pytest

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR

if not (GOLDEN_DIR / "MANIFEST.json").is_file() or not DEMO_CHECKPOINT.is_file():
    pytest.skip("needs golden/MANIFEST.json and golden/checkpoints/demo.pt (mpx golden generate)", allow_module_level=True)

from mobileposer_export.validation.golden import verify_artifact  # noqa: E402
from test_golden import report_text  # noqa: E402

EVERY_SEQUENCE = "stream_fp32_ios17.mlpackage"
ON_FOUR_SEQUENCES = ["stream_fp32_ios18.mlpackage", "compat_fp32_ios18.mlpackage", "stream_fp16_ios18.mlpackage",
                     "stream_coreml-w8_ios17.mlpackage", "stream_mixed_ios18.mlpackage"]
FOUR_SEQUENCES = ["walk_lw_rp_h", "jumping_jacks_lw_lp_h", "mixed_rw_rp", "idle_lp"]


@pytest.mark.parametrize("name", [EVERY_SEQUENCE] + ON_FOUR_SEQUENCES)
def test_coreml_artifacts_meet_golden_budgets(demo_artifact, name):
    report = verify_artifact(demo_artifact(name), sequences=None if name == EVERY_SEQUENCE else FOUR_SEQUENCES)
    assert report["passed"], report_text(report)
