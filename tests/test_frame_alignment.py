"""Which input frame an online output describes, found from the network itself (facts page: the call
fed frame i describes frame i - 4), not from the formula that writes `frame_index`."""

from __future__ import annotations

import numpy as np
import pytest

from mobileposer_export.validation.compare import load_sequence
from mobileposer_export.defaults import DEMO_CHECKPOINT, GOLDEN_DIR
from mobileposer_export.model.torch_backend import TorchReference

if not DEMO_CHECKPOINT.is_file() or not (GOLDEN_DIR / "sequences" / "walk_lw_rp_h.npz").is_file():
    pytest.skip("needs the bundled demo checkpoint and golden sequences", allow_module_level=True)


@pytest.mark.parametrize("mode", ["compat", "stream"])
def test_an_input_impulse_moves_most_the_output_that_claims_its_frame(demo_model, mode):
    """The joints network answers an acceleration impulse at frame j most strongly at the window
    position that holds frame j; the output row whose frame_index is j must be that one."""
    model, skeleton = demo_model
    bumped_frame = 50
    imu = load_sequence(GOLDEN_DIR / "sequences" / "walk_lw_rp_h.npz").imu[:70]
    bumped = imu.copy()
    bumped[bumped_frame, 0:3] += 1.0  # left wrist acceleration, one frame
    plain = TorchReference(model, skeleton, mode).run(imu)
    moved = TorchReference(model, skeleton, mode).run(bumped)
    response = np.abs(moved["joints"] - plain["joints"]).reshape(len(imu), -1).sum(axis=1)
    strongest = int(np.argmax(response))
    assert response[strongest] > 3 * np.median(response[response > 0])  # a clear peak, not noise
    assert moved["frame_index"][strongest] == bumped_frame, (
        f"row {strongest} answers frame {bumped_frame} most, but claims frame {moved['frame_index'][strongest]}")
