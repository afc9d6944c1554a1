"""The typed precision plan: its file format, validation and bytes."""

from __future__ import annotations

import json

import pytest

from mobileposer_export.validation.golden import GOLDEN_DIR
from reference_runtime.artifacts.config import Precision, load_plan, plan_bytes, write_plan
from reference_runtime.errors import InputError

GOLDEN_PLANS = sorted((GOLDEN_DIR / "plans").glob("*.json"))


@pytest.mark.parametrize("path", GOLDEN_PLANS, ids=[p.name for p in GOLDEN_PLANS])
def test_golden_plans_read_and_write_back_byte_identical(path, tmp_path):
    plan = load_plan(path)
    assert plan_bytes(plan) == path.read_bytes()
    out = write_plan(tmp_path / path.name, plan)
    assert out.read_bytes() == path.read_bytes()


def _plan_file(tmp_path, **changes):
    raw = json.loads(GOLDEN_PLANS[0].read_text())
    raw.update(changes)
    path = tmp_path / "plan.json"
    path.write_text(json.dumps(raw))
    return path


def test_plan_refuses_v1_and_bad_fields_in_one_line_naming_file_and_field(tmp_path):
    with pytest.raises(InputError, match="format_version.*expected 2, got 1.*mpx quantize --auto") as info:
        load_plan(_plan_file(tmp_path, format_version=1))
    assert str(tmp_path / "plan.json") in str(info.value)
    cases = {"nodes./rnn/LSTM": {"nodes": {"/rnn/LSTM": "int4"}}, "op_types.LSTM": {"op_types": {"LSTM": "w8"}},
             "default": {"default": "int8-static"}, "nodes": {"nodes": ["/rnn/LSTM"]}}
    for field, change in cases.items():
        with pytest.raises(InputError) as info:
            load_plan(_plan_file(tmp_path, **change))
        message = str(info.value)
        assert str(tmp_path / "plan.json") in message and f"field '{field}'" in message and "\n" not in message, message


def test_plan_resolves_node_then_op_type_then_default(tmp_path):
    plan = load_plan(_plan_file(tmp_path, nodes={"/rnn/LSTM": "fp32"}, op_types={"LSTM": "int8"}, default="fp16"))
    assert plan.precision_for("/rnn/LSTM", "LSTM") is Precision.FP32
    assert plan.precision_for("/rnn/LSTM_1", "LSTM") is Precision.INT8
    assert plan.precision_for("/linear1/MatMul", "MatMul") is Precision.FP16
    written = json.loads(plan_bytes(plan))
    assert (written["default"], written["op_types"]) == ("fp16", {"LSTM": "int8"})
    again = load_plan(write_plan(tmp_path / "again.json", plan))
    assert (again.nodes, again.op_types, again.default) == (plan.nodes, plan.op_types, plan.default)
