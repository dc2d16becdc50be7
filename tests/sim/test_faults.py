"""Fault specs, the CLI's KIND@STATE form, the schedule, and each fault's effect on the rig."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from liverfsm.drivers.sim.faults import FaultSchedule, FaultSpec, parse_fault


@pytest.mark.parametrize(
    ("text", "kind", "state", "at_s", "magnitude"),
    [
        ("force_spike@Contact", "force_spike", "Contact", 0.0, None),
        ("frame_freeze@Acquire+2.5", "frame_freeze", "Acquire", 2.5, None),
        ("force_spike@Image=60", "force_spike", "Image", 0.0, 60.0),
        ("frame_dropout@HVSearch+1=0.5", "frame_dropout", "HVSearch", 1.0, 0.5),
        ("protective_stop", "protective_stop", None, 0.0, None),
        ("no_body@*", "no_body", None, 0.0, None),
        ("  no_body@Locate  ", "no_body", "Locate", 0.0, None),
    ],
)
def test_parse_fault_accepts_the_cli_forms(text, kind, state, at_s, magnitude):
    f = parse_fault(text)
    assert (f.kind, f.state, f.at_s, f.magnitude) == (kind, state, at_s, magnitude)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "expected KIND"),
        ("force_spike@", "expected KIND"),
        ("spike@Contact", "unknown kind 'spike'"),
        ("force_spike@Contact+x", "expected KIND"),
        ("force_spike@Contact=-5", "expected KIND"),
        ("force_spike@Contact=0", "greater than 0"),
        ("protective_stop@Contact=3", "takes no magnitude"),
        ("force_spike@@Contact", "expected KIND"),
    ],
)
def test_parse_fault_rejects_bad_input_with_one_line(text, message):
    with pytest.raises(ValueError, match=message) as exc:
        parse_fault(text)
    assert "\n" not in str(exc.value)


def test_fault_spec_is_strict():
    with pytest.raises(ValidationError):
        FaultSpec(kind="earthquake")  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        FaultSpec(kind="force_spike", when="now")  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        FaultSpec(kind="force_spike", at_s=-1.0)
    assert FaultSpec(kind="force_spike").spike_n() == 80.0


def test_schedule_fires_in_its_state_after_the_delay():
    s = FaultSchedule(
        [
            FaultSpec(kind="force_spike", state="Contact", at_s=1.0),
            FaultSpec(kind="frame_freeze", state="Acquire", magnitude=2.0),
            FaultSpec(kind="no_body"),
            FaultSpec(kind="protective_stop", state="Contact"),
        ]
    )
    assert s.robot_faults
    assert s.active("force_spike", 5.0) is None  # no state entered yet
    s.enter("Contact", 10.0)
    assert s.active("force_spike", 10.5) is None
    assert s.active("force_spike", 11.0) is not None
    assert s.active("frame_freeze", 11.0) is None
    assert s.active("no_body", 0.0) is not None  # whole-run faults need no state
    assert s.fire_once("protective_stop", 10.0) is not None
    assert s.fire_once("protective_stop", 10.1) is None  # a latch fires once per entry
    s.enter("Acquire", 20.0)
    assert s.active("force_spike", 21.0) is None  # left its state
    assert s.active("frame_freeze", 21.9) is not None
    assert s.active("frame_freeze", 22.0) is None  # lasted its magnitude (2 s)
    s.enter("Contact", 30.0)
    assert s.fire_once("protective_stop", 30.0) is not None  # a new entry fires again
    assert not FaultSchedule([FaultSpec(kind="no_body")]).robot_faults
