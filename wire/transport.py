"""Open a python-can bus from one spec string (see DESIGN.md, "Bus specs").

Specs:
  socketcan:CHANNEL                 a SocketCAN device, e.g. socketcan:vcan0
  udp_multicast[:GROUP][@NETNS]     python-can udp_multicast on an IPv4 group (default 239.74.163.2),
                                    created inside private namespace NETNS, or in the calling thread's
                                    namespace when that one is private (loopback only); refused otherwise
  virtual:NAME                      python-can virtual channel NAME (one process only)
  can:INTERFACE:CHANNEL[:BITRATE]   any other python-can interface, handed to
                                    can.Bus(interface=INTERFACE, channel=CHANNEL[, bitrate=BITRATE]) as it
                                    is, e.g. can:pcan:PCAN_USBBUS1:500000, can:slcan:/dev/ttyACM0
  auto                              socketcan:vcan0 if /sys/class/net/vcan0 exists; else udp_multicast in
                                    the namespace `netns` or $VSTB_NETNS; else virtual:vstb

`can.detect_available_configs()` is never called: without arguments it starts a socketcand
beacon listener on a UDP port. vcan0 is detected by reading /sys/class/net.
"""

from __future__ import annotations

import collections
import contextlib
import ipaddress
import math
import os
import socket
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

import can
import msgpack
from can.interfaces.udp_multicast import UdpMulticastBus

from wire.errors import WireError
from wire.netns import NetnsError, enter_netns, netns_exists, thread_in_private_netns

DEFAULT_GROUP = "239.74.163.2"
"""IPv4 multicast group: python-can's IPv6 default does not deliver in a loopback-only namespace."""

UDP_MULTICAST_PORT = 43113
"""python-can's udp_multicast port (the namespace, not the port, keeps buses apart)."""

SYS_CLASS_NET = "/sys/class/net"
NETNS_ENV = "VSTB_NETNS"
AUTO_VIRTUAL_CHANNEL = "vstb"

_USAGE = (
    "use one of socketcan:vcan0, udp_multicast:239.74.163.2@NETNS, virtual:NAME, "
    "can:INTERFACE:CHANNEL[:BITRATE], auto (see docs/wire.md)"
)

SPEC_HELP = (
    "bus spec: auto, socketcan:vcan0, udp_multicast:GROUP@NETNS, virtual:NAME, or any python-can adapter "
    "as can:INTERFACE:CHANNEL[:BITRATE] (can:pcan:PCAN_USBBUS1:500000, can:slcan:/dev/ttyACM0)"
)
"""The --can help of every command that takes a bus spec."""

ADAPTER_PREFIX = "can"
"""`can:INTERFACE:CHANNEL[:BITRATE]`: any python-can interface (PEAK, Kvaser, Vector, slcan, gs_usb...)."""

NETWORK_INTERFACES = {
    "udp_multicast": "use the udp_multicast:GROUP@NETNS spec, which keeps its socket in a private namespace",
    "socketcand": "socketcand carries CAN over TCP to a remote host; expose the adapter locally instead",
}
"""python-can interfaces that send CAN frames over IP: refused behind `can:`, where nothing would keep the
frames on this machine (see udp_multicast's namespace check)."""


class BusSpecError(WireError, ValueError):
    """A bus spec is malformed or cannot be opened here; the message says what to do."""


@dataclass(frozen=True)
class BusSpec:
    """A parsed bus spec."""

    interface: str
    """python-can interface: socketcan, udp_multicast, virtual, or any other behind can:."""
    channel: str
    netns: str | None = None
    """For udp_multicast: the namespace to create the socket in (None: the calling thread's)."""
    bitrate: int | None = None
    """For a can: spec: the bit rate handed to can.Bus (bit/s); None leaves the adapter's own."""
    adapter: bool = False
    """True for a can:INTERFACE:CHANNEL spec, opened with can.Bus as it is."""

    def __str__(self) -> str:
        if self.adapter:
            text = f"{ADAPTER_PREFIX}:{self.interface}:{self.channel}"
            return f"{text}:{self.bitrate}" if self.bitrate is not None else text
        text = f"{self.interface}:{self.channel}"
        return f"{text}@{self.netns}" if self.netns else text


def vcan0_present(device: str = "vcan0") -> bool:
    """True when the kernel has a network device of that name (SocketCAN's vcan0)."""
    return os.path.exists(os.path.join(SYS_CLASS_NET, device))


def resolve_spec(spec: str, netns: str | None = None) -> str:
    """Return the concrete spec that `spec` means on this machine (only `auto` changes).

    `auto`: socketcan:vcan0 when /sys/class/net/vcan0 exists; else udp_multicast in namespace
    `netns` (or $VSTB_NETNS) when it exists; else udp_multicast in the calling thread's namespace
    when that is private (loopback only); else virtual:vstb (one process only).
    """
    if spec.strip() != "auto":
        return spec.strip()
    if vcan0_present():
        return "socketcan:vcan0"
    name = netns or os.environ.get(NETNS_ENV) or None
    if name:
        if not netns_exists(name):
            raise BusSpecError(
                f"auto: network namespace {name!r} (from {'netns' if netns else '$' + NETNS_ENV}) does "
                f"not exist; create it (wire.netns.PrivateNamespace or `ip netns add {name}`) "
                f"or unset {NETNS_ENV}"
            )
        return f"udp_multicast:{DEFAULT_GROUP}@{name}"
    if thread_in_private_netns():
        return f"udp_multicast:{DEFAULT_GROUP}"
    return f"virtual:{AUTO_VIRTUAL_CHANNEL}"


def parse_spec(spec: str) -> BusSpec:
    """Parse a concrete spec (not `auto`) into a BusSpec; BusSpecError names what is wrong."""
    text = spec.strip()
    if not text:
        raise BusSpecError(f"empty bus spec; {_USAGE}")
    interface, _, rest = text.partition(":")
    if interface == ADAPTER_PREFIX:
        return _parse_adapter_spec(spec, rest)
    if interface.startswith("udp_multicast"):
        interface, _, netns_part = interface.partition("@")
        if netns_part:
            rest = f"{rest}@{netns_part}" if rest else f"@{netns_part}"
    if interface == "socketcan":
        if not rest:
            raise BusSpecError(f"bus spec {spec!r}: socketcan needs a device, e.g. socketcan:vcan0")
        return BusSpec("socketcan", rest)
    if interface == "virtual":
        if not rest:
            raise BusSpecError(f"bus spec {spec!r}: virtual needs a channel name, e.g. virtual:vstb")
        return BusSpec("virtual", rest)
    if interface == "udp_multicast":
        group, _, netns = rest.partition("@")
        group = group or DEFAULT_GROUP
        try:
            address = ipaddress.ip_address(group)
        except ValueError:
            raise BusSpecError(
                f"bus spec {spec!r}: {group!r} is not an IP address; use an IPv4 multicast group "
                f"such as {DEFAULT_GROUP}"
            ) from None
        if address.version != 4 or not address.is_multicast:
            raise BusSpecError(
                f"bus spec {spec!r}: {group} is not an IPv4 multicast group (224.0.0.0/4); IPv6 groups do "
                f"not deliver in a loopback-only namespace, use {DEFAULT_GROUP}"
            )
        if "@" in rest and not netns:
            raise BusSpecError(f"bus spec {spec!r}: empty namespace name after '@'")
        return BusSpec("udp_multicast", group, netns or None)
    if interface == "auto":
        raise BusSpecError("bus spec 'auto' must be resolved first: call resolve_spec('auto')")
    if interface in can.interfaces.VALID_INTERFACES:
        raise BusSpecError(f"bus spec {spec!r}: for python-can's {interface!r} interface write "
                           f"can:{text} (can:INTERFACE:CHANNEL[:BITRATE])")
    raise BusSpecError(f"bus spec {spec!r}: unknown transport {interface!r}; {_USAGE}")


def _parse_adapter_spec(spec: str, rest: str) -> BusSpec:
    """`INTERFACE:CHANNEL[:BITRATE]` of a can: spec; a last field of digits is the bit rate (bit/s)."""
    usage = ("expected can:INTERFACE:CHANNEL[:BITRATE], e.g. can:pcan:PCAN_USBBUS1:500000 or "
             "can:slcan:/dev/ttyACM0")
    interface, _, channel = rest.partition(":")
    if not interface:
        raise BusSpecError(f"bus spec {spec!r}: no python-can interface after 'can:'; {usage}")
    if interface in NETWORK_INTERFACES:
        raise BusSpecError(f"bus spec {spec!r}: refusing python-can interface {interface!r} behind can:, "
                           f"it sends CAN over IP; {NETWORK_INTERFACES[interface]}")
    bitrate = None
    head, _, last = channel.rpartition(":")
    if head and (not last or (last[0].isdigit() and not last.isdigit())):
        raise BusSpecError(f"bus spec {spec!r}: bit rate {last!r} is not a whole number of bit/s; {usage}")
    if head and last.isdigit():
        channel, bitrate = head, int(last)
        if bitrate <= 0:
            raise BusSpecError(f"bus spec {spec!r}: bit rate {bitrate} must be > 0 bit/s; {usage}")
    if not channel:
        raise BusSpecError(f"bus spec {spec!r}: no channel for interface {interface!r}; {usage}")
    return BusSpec(interface, channel, bitrate=bitrate, adapter=True)


def _open_adapter(parsed: BusSpec, spec: str) -> can.BusABC:
    """can.Bus(interface, channel[, bitrate]) as the spec says; any failure names the spec."""
    options: dict[str, object] = {"interface": parsed.interface, "channel": parsed.channel}
    if parsed.bitrate is not None:
        options["bitrate"] = parsed.bitrate
    try:
        return can.Bus(**options)
    except Exception as exc:  # drivers raise CanError, OSError, ImportError, usb errors...: name them all
        raise BusSpecError(
            f"bus spec {spec!r}: python-can could not open interface {parsed.interface!r} channel "
            f"{parsed.channel!r}: {type(exc).__name__}: {exc}"
        ) from exc


def _open_udp_multicast(parsed: BusSpec, spec: str) -> can.BusABC:
    if parsed.netns is not None and not netns_exists(parsed.netns):
        raise BusSpecError(
            f"bus spec {spec!r}: network namespace {parsed.netns!r} does not exist; create it "
            f"(wire.netns.PrivateNamespace, or `ip netns add {parsed.netns}`, lo up, "
            f"`ip -n {parsed.netns} route add 224.0.0.0/4 dev lo`)"
        )
    entering = enter_netns(parsed.netns) if parsed.netns else contextlib.nullcontext()
    try:
        with entering:
            if not thread_in_private_netns():
                where = f"namespace {parsed.netns!r}" if parsed.netns else "the host namespace"
                raise BusSpecError(
                    f"refusing to open {spec!r}: {where} has interfaces other than lo, so multicast CAN "
                    "frames could leave this machine and reach other testbeds; name a private namespace "
                    "(udp_multicast:GROUP@NETNS, made by wire.netns.PrivateNamespace) or use virtual:NAME"
                )
            return PrivateUdpMulticastBus(parsed.channel)
    except NetnsError as exc:
        raise BusSpecError(f"bus spec {spec!r}: {exc}") from exc
    except can.CanError as exc:
        raise BusSpecError(f"bus spec {spec!r}: python-can could not open udp_multicast: {exc}") from exc


def open_bus(spec: str, netns: str | None = None) -> can.BusABC:
    """Open the python-can bus that `spec` names (`auto` is resolved with `netns` first).

    Raises BusSpecError with what was wrong and what to do.
    """
    concrete = resolve_spec(spec, netns=netns)
    parsed = parse_spec(concrete)
    if parsed.adapter:  # a SocketCAN adapter behind can: gets its receive buffer too
        return _with_receive_buffer(_open_adapter(parsed, concrete))
    if parsed.interface == "virtual":
        return can.Bus(interface="virtual", channel=parsed.channel, receive_own_messages=False)
    if parsed.interface == "socketcan":
        if not vcan0_present(parsed.channel):
            raise BusSpecError(
                f"bus spec {concrete!r}: no CAN device {parsed.channel!r} in {SYS_CLASS_NET}; create it with "
                "`make vcan` (needs SocketCAN in the kernel) or use --can auto"
            )
        try:
            bus = can.Bus(interface="socketcan", channel=parsed.channel)
        except (OSError, can.CanError) as exc:
            raise BusSpecError(
                f"bus spec {concrete!r}: cannot open SocketCAN {parsed.channel!r}: {exc}"
            ) from exc
        return _with_receive_buffer(bus)
    return _open_udp_multicast(parsed, concrete)


def _with_receive_buffer(bus: can.BusABC) -> can.BusABC:
    """Enlarge the receive buffer of a bus that has a kernel socket (python-can's SocketcanBus.socket)."""
    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket):
        bus.vstb_receive_buffer = enlarge_receive_buffer(sock)  # type: ignore[attr-defined]
    return bus


SATURATED_BUS_FPS = 1_000_000 // 111
"""Frames/s of a saturated 1 Mbit/s CAN bus: the shortest 8-byte standard frame is 111 bits with its
interframe space (no stuffing), so at most 9009 frames/s."""
KERNEL_BYTES_PER_FRAME = 832
"""What one received frame costs a socket's receive buffer (the kernel counts the whole socket buffer,
not the payload): measured on a udp_multicast socket in a private namespace here, 2,097,152 bytes of
buffer held 2,520 frames. A SocketCAN frame's buffer is of the same size."""
RECEIVE_BUFFER_S = 2.0
"""Seconds of a saturated bus the CAN socket's receive buffer holds: a receiver starved of CPU for that
long loses nothing (issue 14 asks at least 1 s)."""
RECEIVE_BUFFER_BYTES = math.ceil(SATURATED_BUS_FPS * RECEIVE_BUFFER_S * KERNEL_BYTES_PER_FRAME / 2)
"""What we ask with SO_RCVBUF(FORCE): Linux doubles the value asked (the doubled value is what it counts
against and what getsockopt reports), so half the bytes of RECEIVE_BUFFER_S of frames."""
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33 if sys.platform.startswith("linux") else None)
"""Linux's SO_RCVBUFFORCE (33): as root, SO_RCVBUF without the net.core.rmem_max cap; Python has no name
for it."""


@dataclass(frozen=True)
class ReceiveBuffer:
    """A CAN socket's receive buffer as asked and as the kernel gave it (getsockopt)."""

    asked_bytes: int
    got_bytes: int
    """SO_RCVBUF read back: Linux reports the doubled value it counts against."""
    forced: bool
    """SO_RCVBUFFORCE worked (root): net.core.rmem_max did not cap it."""

    @property
    def seconds_at_saturated_bus(self) -> float:
        """How long a saturated 1 Mbit/s bus takes to fill it (s)."""
        return self.got_bytes / KERNEL_BYTES_PER_FRAME / SATURATED_BUS_FPS

    def describe(self) -> str:
        """One line for a log: the size, how long it holds a saturated bus, and a warning if short."""
        text = (f"CAN socket receive buffer {self.got_bytes} bytes (asked {self.asked_bytes}, "
                f"{'SO_RCVBUFFORCE' if self.forced else 'SO_RCVBUF'}): "
                f"{self.seconds_at_saturated_bus:.2f} s of a saturated 1 Mbit/s bus")
        if self.seconds_at_saturated_bus < 1.0:
            text += (f"; warning: under 1 s, frames are lost if this process is starved of CPU that long. "
                     f"The kernel capped the size at net.core.rmem_max ({_rmem_max()}); raising it "
                     f"(sysctl -w net.core.rmem_max={2 * self.asked_bytes}) is your choice")
        return text


def _rmem_max() -> str:
    try:
        with open("/proc/sys/net/core/rmem_max") as f:
            return f.read().strip()
    except OSError:
        return "unknown"


def enlarge_receive_buffer(sock: socket.socket, size_bytes: int = RECEIVE_BUFFER_BYTES) -> ReceiveBuffer:
    """Ask for `size_bytes` of receive buffer (SO_RCVBUFFORCE as root, else SO_RCVBUF, which the kernel
    caps by net.core.rmem_max) and read back what was given."""
    forced = False
    if SO_RCVBUFFORCE is not None:
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, size_bytes)
            forced = True
        except OSError:  # not root (EPERM): the capped option below
            pass
    if not forced:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size_bytes)
    return ReceiveBuffer(size_bytes, sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF), forced)


def receive_buffer(bus: can.BusABC) -> ReceiveBuffer | None:
    """The receive buffer `open_bus` gave the bus's socket (None for a virtual bus, which has none)."""
    return getattr(bus, "vstb_receive_buffer", None)


class PrivateUdpMulticastBus(UdpMulticastBus):
    """python-can udp_multicast that behaves like one SocketCAN socket on a shared wire.

    Multicast on `lo` loops a socket's own frames back to it; SocketCAN does not (by default), so
    this bus tags what it sends (the packed `channel` field) and drops its own echoes. A datagram
    that does not unpack as a CAN frame is counted in `malformed` and dropped, never raised.

    A datagram holds one frame (python-can's format: a msgpack map, what `send` writes) or a burst
    (`send_burst`: a msgpack array of such maps, in order). A burst wakes the peers once instead of once
    a frame: in lockstep every tick is two bursts, and on a shared machine the wake-ups, not the bytes,
    were what a tick cost (docs/benchmarks.md, "CPU per tick of a Monte Carlo run"). Received, a burst's
    frames come out of `recv` one at a time, in order, with the datagram's timestamp.
    """

    def __init__(self, channel: str, port: int = UDP_MULTICAST_PORT, hop_limit: int = 1) -> None:
        super().__init__(channel=channel, port=port, hop_limit=hop_limit, fd=False)
        self._tag = f"vstb-{os.getpid()}-{id(self):x}"
        self._echo_mark = msgpack.packb("channel") + msgpack.packb(self._tag)
        """How this bus's own frames carry its tag, length prefix included: found in a datagram, it is an
        echo, dropped before it is unpacked (half of what a lockstep peer receives is its own frames)."""
        self.channel_info = f"udp_multicast:{channel}"
        self.vstb_receive_buffer = enlarge_receive_buffer(self._multicast._socket)
        largest = msgpack.packb(self._fields(can.Message(timestamp=-1e300, arbitration_id=0x1FFFFFFF,
                                                         is_extended_id=True, data=bytes(8))),
                                use_bin_type=True)
        self.burst_frames = (self._multicast.max_buffer - BURST_HEADER_BYTES) // len(largest)
        """The most frames one burst datagram holds: what fits the receivers' buffer (python-can's
        max_buffer) at the largest packed frame; a longer burst goes as several datagrams."""
        self._pending: collections.deque[can.Message] = collections.deque()
        """Frames of a received burst not yet returned by `recv`."""
        self.malformed = 0
        """Datagrams, or frames of a burst, dropped because they did not unpack as a CAN frame."""
        self.own_echoes = 0
        """Own datagrams looped back by multicast and dropped."""
        self.bursts_rx = 0
        """Burst datagrams received from other buses."""

    def _fields(self, msg: can.Message) -> dict:
        return {
            "timestamp": msg.timestamp,
            "arbitration_id": msg.arbitration_id,
            "is_extended_id": msg.is_extended_id,
            "is_remote_frame": msg.is_remote_frame,
            "is_error_frame": msg.is_error_frame,
            "channel": self._tag,
            "dlc": msg.dlc,
            "data": bytes(msg.data),
            "is_fd": False,
            "bitrate_switch": False,
            "error_state_indicator": False,
        }

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send `msg` to every other bus in the namespace (the caller's message is not modified)."""
        self._multicast.send(msgpack.packb(self._fields(msg), use_bin_type=True), timeout)

    def send_burst(self, msgs: Sequence[can.Message], timeout: float | None = None) -> None:
        """Send `msgs`, in order, as one datagram (at most `burst_frames` of them). Raises like `send`."""
        if len(msgs) > self.burst_frames:
            raise ValueError(f"a burst holds at most {self.burst_frames} frames, got {len(msgs)}")
        self._multicast.send(msgpack.packb([self._fields(m) for m in msgs], use_bin_type=True), timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._pending:
            return self._pending.popleft(), False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            result = self._multicast.recv(remaining)
            if not result:
                return None, False
            data, _sender, timestamp = result
            if self._echo_mark in data:
                self.own_echoes += 1
                continue
            try:
                unpacked = msgpack.unpackb(data, raw=False)
            except Exception:  # msgpack's errors: a datagram that is not msgpack at all is dropped
                self.malformed += 1
                continue
            if isinstance(unpacked, list):
                self.bursts_rx += 1
                for fields in unpacked:
                    message = self._message(fields, timestamp)
                    if message is not None:
                        self._pending.append(message)
                if self._pending:
                    return self._pending.popleft(), False
                continue
            message = self._message(unpacked, timestamp)
            if message is not None:
                return message, False

    def _message(self, fields: object, timestamp: float) -> can.Message | None:
        """One unpacked frame as a can.Message, or None (counted) if it is malformed or our own."""
        try:
            if not isinstance(fields, dict):
                raise TypeError(f"a frame is a msgpack map, got {type(fields).__name__}")
            if fields.get("is_fd"):
                raise ValueError("CAN FD frame on a CAN 2.0 bus")
            channel = fields.get("channel")
            fields["timestamp"] = timestamp
            fields["channel"] = self.channel_info
            message = can.Message(check=True, **fields)
        except Exception:  # TypeError, ValueError: anything malformed is dropped
            self.malformed += 1
            return None
        if channel == self._tag:  # our tag with another msgpack header (a str8 for a fixstr): ours still
            self.own_echoes += 1
            return None
        return message


BURST_HEADER_BYTES = 5
"""A msgpack array header is at most 5 bytes (array32)."""


def send_frames(bus: can.BusABC, frames: Sequence[can.Message]) -> list[can.Message]:
    """Send `frames` in order; the ones that went out. On the namespace wire they go as bursts of up to
    `burst_frames` (PrivateUdpMulticastBus.send_burst, a datagram each: all of it or none); on any other
    bus (SocketCAN, an adapter, virtual) a frame each, as CAN carries them. What fails is skipped and the
    rest still goes."""
    if isinstance(bus, PrivateUdpMulticastBus):
        size, send = bus.burst_frames, bus.send_burst
    else:
        size, send = 1, lambda one: bus.send(one[0])
    sent: list[can.Message] = []
    for start in range(0, len(frames), size):
        group = frames[start:start + size]
        try:
            send(group)
        except (can.CanError, OSError):
            continue
        sent.extend(group)
    return sent
