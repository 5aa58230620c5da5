"""Bus specs, the private namespace as the wire, and refusal of multicast outside one."""

from __future__ import annotations

import os
import socket
import subprocess
import threading

import can
import msgpack
import pytest

from wire.netns import NetnsError, PrivateNamespace, enter_netns, thread_in_private_netns
from wire.transport import (
    DEFAULT_GROUP,
    UDP_MULTICAST_PORT,
    BusSpecError,
    PrivateUdpMulticastBus,
    open_bus,
    parse_spec,
    resolve_spec,
    send_frames,
    vcan0_present,
)


def test_parse_specs() -> None:
    assert str(parse_spec("socketcan:vcan0")) == "socketcan:vcan0"
    assert str(parse_spec("virtual:bench")) == "virtual:bench"
    spec = parse_spec("udp_multicast:239.74.163.2@vstb-ns")
    assert (spec.interface, spec.channel, spec.netns) == ("udp_multicast", "239.74.163.2", "vstb-ns")
    assert parse_spec("udp_multicast@ns1").channel == DEFAULT_GROUP
    assert parse_spec("udp_multicast").netns is None


@pytest.mark.parametrize(
    ("spec", "needle"),
    [
        ("", "empty bus spec"),
        ("canbus:0", "unknown transport 'canbus'"),
        ("socketcan:", "needs a device"),
        ("virtual:", "needs a channel name"),
        ("udp_multicast:ff15::1@ns", "not an IPv4 multicast group"),
        ("udp_multicast:10.0.0.1@ns", "not an IPv4 multicast group"),
        ("udp_multicast:bogus@ns", "not an IP address"),
        ("udp_multicast:239.74.163.2@", "empty namespace name"),
    ],
)
def test_bad_specs_say_what_is_wrong(spec: str, needle: str) -> None:
    with pytest.raises(BusSpecError, match=needle):
        open_bus(spec)


def test_socketcan_without_device_says_make_vcan() -> None:
    if vcan0_present("vstbnodev0"):
        pytest.skip("a device named vstbnodev0 exists")
    with pytest.raises(BusSpecError, match="make vcan"):
        open_bus("socketcan:vstbnodev0")


def test_missing_namespace_says_how_to_create_it() -> None:
    with pytest.raises(BusSpecError, match="does not exist.*ip netns add"):
        open_bus("udp_multicast:239.74.163.2@vstb-no-such-ns")


def test_udp_multicast_refused_outside_private_namespace() -> None:
    if thread_in_private_netns():
        pytest.skip("this test runs inside a loopback-only namespace already")
    with pytest.raises(BusSpecError, match="refusing.*interfaces other than lo"):
        open_bus(f"udp_multicast:{DEFAULT_GROUP}")


def test_auto_resolution(monkeypatch: pytest.MonkeyPatch, private_netns: PrivateNamespace) -> None:
    monkeypatch.delenv("VSTB_NETNS", raising=False)
    if vcan0_present():
        assert resolve_spec("auto") == "socketcan:vcan0"
        return
    assert (
        resolve_spec("auto", netns=private_netns.name)
        == f"udp_multicast:{DEFAULT_GROUP}@{private_netns.name}"
    )
    monkeypatch.setenv("VSTB_NETNS", private_netns.name)
    assert resolve_spec("auto") == f"udp_multicast:{DEFAULT_GROUP}@{private_netns.name}"
    monkeypatch.setenv("VSTB_NETNS", "vstb-missing-ns")
    with pytest.raises(BusSpecError, match="vstb-missing-ns.*does not exist"):
        resolve_spec("auto")
    monkeypatch.delenv("VSTB_NETNS")
    if not thread_in_private_netns():
        assert resolve_spec("auto") == "virtual:vstb"
    assert resolve_spec("virtual:x") == "virtual:x"


def test_virtual_bus_exchanges_frames() -> None:
    a = open_bus("virtual:test-virtual-exchange")
    b = open_bus("virtual:test-virtual-exchange")
    try:
        a.send(can.Message(arbitration_id=0x10, data=b"\x01\x02", is_extended_id=False))
        got = b.recv(timeout=1.0)
        assert got is not None and got.arbitration_id == 0x10 and bytes(got.data) == b"\x01\x02"
        assert a.recv(timeout=0.0) is None  # no echo of own frames
    finally:
        a.shutdown()
        b.shutdown()


def _udp_socket_lines(ss_output: str) -> list[str]:
    pid = f"pid={os.getpid()},"
    return [line for line in ss_output.splitlines() if f":{UDP_MULTICAST_PORT}" in line and pid in line]


def test_socket_lives_only_in_the_namespace(private_netns: PrivateNamespace) -> None:
    bus = open_bus(f"udp_multicast:{DEFAULT_GROUP}@{private_netns.name}")
    try:
        assert isinstance(bus, PrivateUdpMulticastBus)
        inside = private_netns.run(["ss", "-uanp"])
        assert inside.returncode == 0, inside.stderr
        assert len(_udp_socket_lines(inside.stdout)) == 1
        host = subprocess.run(["ss", "-uanp"], capture_output=True, text=True, check=True)
        assert _udp_socket_lines(host.stdout) == []
        assert not thread_in_private_netns()  # this thread was switched back
    finally:
        bus.shutdown()


def test_two_buses_in_namespace_exchange_and_drop_own_echo(private_netns: PrivateNamespace) -> None:
    spec = f"udp_multicast:{DEFAULT_GROUP}@{private_netns.name}"
    a = open_bus(spec)
    b = open_bus(spec)
    try:
        for i in range(50):
            a.send(can.Message(arbitration_id=0x100 + i, data=bytes([i] * 8), is_extended_id=False))
        got = [b.recv(timeout=2.0) for _ in range(50)]
        assert [m.arbitration_id for m in got if m] == [0x100 + i for i in range(50)]
        assert bytes(got[7].data) == bytes([7] * 8)
        assert a.recv(timeout=0.1) is None
        assert a.own_echoes == 50  # type: ignore[attr-defined]
    finally:
        a.shutdown()
        b.shutdown()


def test_malformed_datagram_counted_and_dropped(private_netns: PrivateNamespace) -> None:
    bus = open_bus(f"udp_multicast:{DEFAULT_GROUP}@{private_netns.name}")
    try:
        with enter_netns(private_netns.name):
            raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            raw.sendto(b"\xc1not msgpack", (DEFAULT_GROUP, UDP_MULTICAST_PORT))
            raw.sendto(b"\x81\xa3foo\x01", (DEFAULT_GROUP, UDP_MULTICAST_PORT))  # a map with a bad key
        finally:
            raw.close()
        peer = open_bus(f"udp_multicast:{DEFAULT_GROUP}@{private_netns.name}")
        try:
            peer.send(can.Message(arbitration_id=0x42, data=b"\x00", is_extended_id=False))
        finally:
            peer.shutdown()
        got = bus.recv(timeout=2.0)
        assert got is not None and got.arbitration_id == 0x42
        assert bus.malformed == 2  # type: ignore[attr-defined]
    finally:
        bus.shutdown()


def _frames(n: int, first_id: int = 0x200) -> list[can.Message]:
    return [can.Message(arbitration_id=first_id + i, data=bytes([i % 256] * (i % 9)), is_extended_id=False)
            for i in range(n)]


def test_a_burst_arrives_as_its_frames_in_order_and_without_echo(private_netns: PrivateNamespace) -> None:
    spec = f"udp_multicast:{DEFAULT_GROUP}@{private_netns.name}"
    a, b = open_bus(spec), open_bus(spec)
    try:
        assert isinstance(a, PrivateUdpMulticastBus) and isinstance(b, PrivateUdpMulticastBus)
        frames = _frames(3 * a.burst_frames + 2)  # four datagrams: the last holds two frames
        assert send_frames(a, frames) == frames
        got = [b.recv(timeout=2.0) for _ in frames]
        assert [(m.arbitration_id, bytes(m.data)) for m in got if m] == [
            (f.arbitration_id, bytes(f.data)) for f in frames]
        assert b.bursts_rx == 4 and b.malformed == 0
        assert b.recv(timeout=0.1) is None
        assert a.recv(timeout=0.1) is None and a.own_echoes == 4
    finally:
        a.shutdown()
        b.shutdown()


def test_a_burst_fits_the_receive_buffer_and_a_longer_one_is_refused(private_netns: PrivateNamespace) -> None:
    bus = open_bus(f"udp_multicast:{DEFAULT_GROUP}@{private_netns.name}")
    try:
        assert isinstance(bus, PrivateUdpMulticastBus)
        largest = [can.Message(timestamp=1e18, arbitration_id=0x1FFFFFFF, is_extended_id=True, data=bytes(8))
                   for _ in range(bus.burst_frames)]
        packed = msgpack.packb([bus._fields(m) for m in largest], use_bin_type=True)
        assert bus.burst_frames >= 16 and len(packed) <= bus._multicast.max_buffer
        too_many = f"at most {bus.burst_frames} frames, got {bus.burst_frames + 1}"
        with pytest.raises(ValueError, match=too_many):
            bus.send_burst(largest + largest[:1])
    finally:
        bus.shutdown()


def test_a_burst_with_a_malformed_frame_keeps_the_others(private_netns: PrivateNamespace) -> None:
    bus = open_bus(f"udp_multicast:{DEFAULT_GROUP}@{private_netns.name}")
    try:
        good = {"timestamp": 0.0, "arbitration_id": 0x31, "is_extended_id": False, "dlc": 1, "data": b"\x05"}
        burst = [good, {"arbitration_id": "not a number"}, 7, dict(good, arbitration_id=0x32)]
        with enter_netns(private_netns.name):
            raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            raw.sendto(msgpack.packb(burst, use_bin_type=True), (DEFAULT_GROUP, UDP_MULTICAST_PORT))
        finally:
            raw.close()
        got = [bus.recv(timeout=2.0) for _ in range(2)]
        assert [m.arbitration_id for m in got if m] == [0x31, 0x32]
        assert bus.malformed == 2 and bus.recv(timeout=0.1) is None
    finally:
        bus.shutdown()


def test_send_frames_on_a_bus_without_bursts_sends_a_frame_each() -> None:
    a = open_bus("virtual:test-send-frames")
    b = open_bus("virtual:test-send-frames")
    try:
        frames = _frames(40)
        assert send_frames(a, frames) == frames
        got = [b.recv(timeout=1.0) for _ in frames]
        assert [m.arbitration_id for m in got if m] == [f.arbitration_id for f in frames]
    finally:
        a.shutdown()
        b.shutdown()


def test_namespaces_isolate_buses(private_netns: PrivateNamespace) -> None:
    with PrivateNamespace() as other:
        a = open_bus(f"udp_multicast:{DEFAULT_GROUP}@{private_netns.name}")
        b = open_bus(f"udp_multicast:{DEFAULT_GROUP}@{other.name}")
        try:
            a.send(can.Message(arbitration_id=0x11, data=b"", is_extended_id=False))
            assert b.recv(timeout=0.3) is None
        finally:
            a.shutdown()
            b.shutdown()
    assert not os.path.exists(f"/run/netns/{other.name}")


def test_enter_netns_is_per_thread(private_netns: PrivateNamespace) -> None:
    """A thread already running keeps the host namespace while another thread is switched."""
    seen: dict[str, bool] = {}
    main_inside = threading.Event()
    looked = threading.Event()

    def other_thread() -> None:
        main_inside.wait(5.0)
        seen["other"] = thread_in_private_netns()
        looked.set()

    worker = threading.Thread(target=other_thread)
    worker.start()
    with enter_netns(private_netns.name):
        seen["inside"] = thread_in_private_netns()
        main_inside.set()
        looked.wait(5.0)
    worker.join()
    seen["after"] = thread_in_private_netns()
    assert seen == {"inside": True, "other": False, "after": False}


def test_namespace_deleted_on_exception() -> None:
    namespace = PrivateNamespace()
    try:
        with namespace:
            name = namespace.name
            assert os.path.exists(f"/run/netns/{name}")
            raise RuntimeError("boom")
    except NetnsError as exc:
        pytest.skip(str(exc))
    except RuntimeError:
        pass
    assert not os.path.exists(f"/run/netns/{name}")


def test_a_signal_while_the_namespace_is_being_made_leaves_none_behind(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """SIGINT/SIGTERM (raised as an exception in the main thread) between `ip netns add` and the rest of
    the set-up: the namespace was made but `with` never entered, so create() itself must delete it."""
    from wire import netns

    ok, reason = netns.namespaces_supported()
    if not ok:
        pytest.skip(reason)
    real_ip = netns._ip
    namespace = PrivateNamespace()

    def interrupted_after_the_add(step):
        if step[0] != "netns":
            assert os.path.exists(f"/run/netns/{namespace.name}")  # the add really ran
            raise KeyboardInterrupt
        return real_ip(step)

    monkeypatch.setattr(netns, "_ip", interrupted_after_the_add)
    with pytest.raises(KeyboardInterrupt):
        namespace.create()
    monkeypatch.undo()
    assert not os.path.exists(f"/run/netns/{namespace.name}") and namespace.created is False


def test_enter_missing_namespace_error() -> None:
    with pytest.raises(NetnsError, match="does not exist"), enter_netns("vstb-never-made"):
        pass


def test_namespace_creation_failure_says_what_to_do(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    with pytest.raises(NetnsError, match="needs root"):
        PrivateNamespace().create()
    monkeypatch.undo()
    with pytest.raises(NetnsError, match="cannot create network namespace"):
        PrivateNamespace(name="bad/name").create()


def test_udp_multicast_bus_gets_its_receive_buffer_and_reports_it(private_netns: PrivateNamespace) -> None:
    """The bus asks for RECEIVE_BUFFER_S of a saturated bus and reads back what the kernel gave."""
    from wire.transport import RECEIVE_BUFFER_BYTES, receive_buffer

    bus = open_bus(f"udp_multicast:{DEFAULT_GROUP}@{private_netns.name}")
    try:
        buffer = receive_buffer(bus)
        assert buffer is not None and buffer.asked_bytes == RECEIVE_BUFFER_BYTES
        if buffer.forced:  # root: no rmem_max cap, and Linux reports the doubled size it counts against
            assert buffer.got_bytes == 2 * RECEIVE_BUFFER_BYTES
            assert buffer.seconds_at_saturated_bus >= 1.9
            assert "warning" not in buffer.describe()
    finally:
        bus.shutdown()


def test_a_short_receive_buffer_is_reported_with_the_rmem_max_warning() -> None:
    from wire.transport import ReceiveBuffer

    text = ReceiveBuffer(asked_bytes=7_500_000, got_bytes=425_984, forced=False).describe()
    assert "425984 bytes" in text and "0.06 s" in text
    assert "warning" in text and "net.core.rmem_max" in text


def test_a_virtual_bus_has_no_receive_buffer() -> None:
    from wire.transport import receive_buffer

    bus = open_bus("virtual:vstb-test-rcvbuf")
    try:
        assert receive_buffer(bus) is None
    finally:
        bus.shutdown()
