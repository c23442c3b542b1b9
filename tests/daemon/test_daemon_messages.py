"""Message models: committed schemas match the models; the fast encoder matches the models."""

from __future__ import annotations

import json

import pytest

from idcmm.daemon.messages import (
    MESSAGES,
    SCHEMA_DIR,
    Leaf,
    TipEncoder,
    TipMessage,
    key,
    schema_text,
)


@pytest.mark.parametrize("leaf", sorted(MESSAGES))
def test_committed_schema_equals_generated(leaf: str):
    committed = (SCHEMA_DIR / f"{leaf}.json").read_text(encoding="utf-8")
    assert committed == schema_text(MESSAGES[leaf]), (
        f"daemon/schemas/{leaf}.json is stale: regenerate with messages.write_schemas()"
    )


def test_tip_encoder_is_valid_json_of_the_model():
    enc = TipEncoder("0123456789abcdef")
    raw = enc.encode(
        7,
        1_700_000_000_123_456_789,
        9001,
        (1.23456789, -2.0, 300.5),
        (0.0, 0.6, -0.8),
        (10.0, 20.000004, 30.0, 359.99999, 0.0),
        3,
    )
    msg = TipMessage.model_validate_json(raw)
    assert msg.seq == 7 and msg.t_ns == 1_700_000_000_123_456_789 and msg.t_device == 9001
    assert msg.tip_mm == [1.2346, -2.0, 300.5]  # four decimals: 0.1 µm
    assert msg.axis == [0.0, 0.6, -0.8]
    assert msg.joint_deg == [10.0, 20.0, 30.0, 359.99999, 0.0]
    assert msg.buttons == 3 and msg.calibration == "0123456789abcdef"
    assert list(json.loads(raw)) == list(TipMessage.model_fields)[:-1]  # same order, no u_mm
    with_u = enc.encode_u(7, 1, None, (1.0, 2.0, 3.0), (0.0, 0.0, 1.0), (0.0,) * 5, 0,
                          (0.0123456, 0.002, 0.0031))  # fmt: skip
    assert list(json.loads(with_u)) == list(TipMessage.model_fields)
    assert TipMessage.model_validate_json(with_u).u_mm == [0.012346, 0.002, 0.0031]


def test_tip_encoder_null_device_time():
    raw = TipEncoder("d").encode(1, 2, None, (0, 0, 0), (0, 0, 1), (0, 0, 0, 0, 0), 0)
    assert json.loads(raw)["t_device"] is None
    TipMessage.model_validate_json(raw)


def test_keys():
    assert key("arm0", Leaf.TIP) == "idcmm/arm0/tip" and key("arm0", "*") == "idcmm/arm0/*"
    assert {str(leaf) for leaf in Leaf} == {"tip", "point", "status", "calibration", "alive"}
