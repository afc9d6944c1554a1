"""Golden suite, Core ML: every window package of the demo checkpoint, run by the MIL interpreter over
every golden sequence (~20 ms a frame) against golden/expected and golden/budgets.toml. A file of its
own so a second test worker can take it beside test_golden.py."""

from __future__ import annotations

import pytest

from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR

if not (GOLDEN_DIR / "MANIFEST.json").is_file() or not DEMO_CHECKPOINT.is_file():
    pytest.skip("needs golden/MANIFEST.json and golden/checkpoints/demo.pt (mpx golden generate)", allow_module_level=True)

from mobileposer_export.validation.golden import verify_artifact  # noqa: E402
from test_golden import report_text  # noqa: E402

COREML_ARTIFACTS = ["stream_fp32_ios17.mlpackage", "stream_fp32_ios18.mlpackage", "compat_fp32_ios18.mlpackage",
                    "stream_fp16_ios18.mlpackage", "stream_coreml-w8_ios17.mlpackage", "stream_mixed_ios18.mlpackage"]


@pytest.mark.parametrize("name", COREML_ARTIFACTS)
def test_coreml_artifacts_meet_golden_budgets(demo_artifact, name):
    report = verify_artifact(demo_artifact(name))
    assert report["passed"], report_text(report)
