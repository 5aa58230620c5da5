"""`can:INTERFACE:CHANNEL[:BITRATE]`: any python-can interface, opened with can.Bus as the spec says.

Only interfaces python-can runs without hardware are opened (virtual); a driver missing from this
machine (PCAN) shows that python-can's own error reaches the user with the spec named.
"""

from __future__ import annotations

import can
import pytest

from firmware_model.errors import VstbError
from gateway.stack import Stack, StackError
from wire.errors import WireError
from wire.transport import BusSpec, BusSpecError, open_bus, parse_spec


@pytest.mark.parametrize(
    ("spec", "parsed"),
    [
        ("can:pcan:PCAN_USBBUS1", BusSpec("pcan", "PCAN_USBBUS1", adapter=True)),
        ("can:pcan:PCAN_USBBUS1:500000", BusSpec("pcan", "PCAN_USBBUS1", bitrate=500000, adapter=True)),
        ("can:slcan:/dev/ttyACM0", BusSpec("slcan", "/dev/ttyACM0", adapter=True)),
        ("can:slcan:/dev/ttyACM0:1000000", BusSpec("slcan", "/dev/ttyACM0", bitrate=1000000, adapter=True)),
        ("can:kvaser:0", BusSpec("kvaser", "0", adapter=True)),
        ("can:vector:0:250000", BusSpec("vector", "0", bitrate=250000, adapter=True)),
        ("can:virtual:rig", BusSpec("virtual", "rig", adapter=True)),
    ],
)
def test_adapter_specs_parse_and_print_back(spec: str, parsed: BusSpec) -> None:
    assert parse_spec(spec) == parsed
    assert str(parsed) == spec


@pytest.mark.parametrize(
    ("spec", "needle"),
    [
        ("can:", "no python-can interface after 'can:'"),
        ("can::x", "no python-can interface after 'can:'"),
        ("can:pcan", "no channel for interface 'pcan'"),
        ("can:pcan:", "no channel for interface 'pcan'"),
        ("can:pcan:PCAN_USBBUS1:", "bit rate '' is not a whole number"),
        ("can:pcan:PCAN_USBBUS1:500k", "bit rate '500k' is not a whole number"),
        ("can:pcan:PCAN_USBBUS1:0", "bit rate 0 must be > 0"),
        ("can:udp_multicast:239.74.163.2", "refusing python-can interface 'udp_multicast'.*namespace"),
        ("can:socketcand:can0", "refusing python-can interface 'socketcand'"),
        ("pcan:PCAN_USBBUS1", "for python-can's 'pcan' interface write can:pcan:PCAN_USBBUS1"),
    ],
)
def test_malformed_adapter_specs_name_what_is_wrong(spec: str, needle: str) -> None:
    with pytest.raises(BusSpecError, match=needle):
        parse_spec(spec)


def test_can_virtual_goes_straight_to_can_bus_and_meets_the_plain_virtual_channel() -> None:
    """can:virtual:NAME is python-can's virtual channel NAME: a frame crosses to virtual:NAME."""
    rx = open_bus("virtual:test-adapter-spec")
    tx = open_bus("can:virtual:test-adapter-spec:500000")
    try:
        assert isinstance(tx, can.interfaces.virtual.VirtualBus)
        tx.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        received = rx.recv(timeout=5.0)
        assert received is not None
        assert (received.arbitration_id, bytes(received.data)) == (0x123, b"\x01\x02")
    finally:
        tx.shutdown()
        rx.shutdown()


def test_missing_adapter_gets_python_cans_own_error_with_the_spec_named() -> None:
    """No PEAK driver here: python-can's error, its type, and the spec, in one WireError."""
    with pytest.raises(BusSpecError) as caught:
        open_bus("can:pcan:PCAN_USBBUS1:500000")
    error = caught.value
    assert isinstance(error, WireError) and isinstance(error, VstbError)
    assert isinstance(error.__cause__, (OSError, can.CanError))  # python-can 4.6: OSError, no pcanbasic
    message = str(error)
    assert "'can:pcan:PCAN_USBBUS1:500000'" in message
    assert type(error.__cause__).__name__ in message and str(error.__cause__) in message


def test_unknown_interface_gets_python_cans_own_error() -> None:
    with pytest.raises(BusSpecError, match=r"can:nosuchadapter:0.*Unknown interface type"):
        open_bus("can:nosuchadapter:0")


def test_stack_refuses_can_virtual_like_virtual_since_it_does_not_cross_processes(tmp_path) -> None:
    with pytest.raises(StackError, match="a virtual bus does not cross processes"):
        Stack(run_dir=tmp_path, can="can:virtual:rig")._choose_transport()
    with pytest.raises(StackError, match="can:pcan: .*no channel"):
        Stack(run_dir=tmp_path, can="can:pcan")._choose_transport()
