"""The emulator's messages against Kinova's real protobuf descriptors.

Runs only where Kinova's ``kortex_api`` wheel is installed (it is not on PyPI; see
README, "Running on the Gen3"): the one skip of the suite, with that reason.
"""

from __future__ import annotations

import importlib

import pytest

from backend.robots.kortex_emulator import messages

kortex_api = pytest.importorskip(
    "kortex_api", reason="Kinova's kortex_api wheel is not installed (not on PyPI)"
)


@pytest.mark.parametrize(("module", "name", "emulated"), messages.CONTRACT)
def test_emulated_fields_exist_in_the_real_message(module, name, emulated):
    real = getattr(importlib.import_module(f"kortex_api.autogen.messages.{module}"), name)
    fields = real.DESCRIPTOR.fields_by_name
    missing = sorted(set(emulated.FIELDS) - set(fields))
    assert not missing, f"{module}.{name} has no field(s) {missing}"


def test_the_gripper_feedback_is_a_member_of_the_tool_feedback_oneof():
    from kortex_api.autogen.messages import InterconnectCyclic_pb2  # noqa: PLC0415

    oneof = InterconnectCyclic_pb2.Feedback.DESCRIPTOR.oneofs_by_name["oneof_tool_feedback"]
    assert "gripper_feedback" in [f.name for f in oneof.fields]


@pytest.mark.parametrize("module", ["Base_pb2", "Common_pb2"])
def test_emulated_enum_values_match(module):
    real = importlib.import_module(f"kortex_api.autogen.messages.{module}")
    emulated = getattr(messages, module)
    for name, value in vars(emulated).items():
        if name.isupper():
            assert getattr(real, name) == value, f"{module}.{name}"
