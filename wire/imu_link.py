"""The IMU link: MAVLink 2 (pymavlink, dialect common) over UDP on 127.0.0.1.

Per IMU sample the sender sends two datagrams, ATTITUDE (roll, pitch, yaw; time_boot_ms) first,
then HIGHRES_IMU (xgyro.. rad/s and xacc.. m/s^2 in the FRD body frame, which is RNAV;
time_usec from the sim clock). A VO fix is VISION_POSITION_ESTIMATE (x, y, yaw in the site
frame; usec). Standard messages, so MAVLink tools can read the stream. Once per second of sim time
the sender also sends HEARTBEAT, from the testbed vehicle (component 1, MAV_COMP_ID_AUTOPILOT1:
MAV_TYPE_GROUND_ROVER, MAV_AUTOPILOT_GENERIC, which is what QGroundControl and MAVProxy need to
show a vehicle) and from the IMU component (200, MAV_COMP_ID_IMU: MAV_AUTOPILOT_INVALID, as
MAVLink asks of a component that is not an autopilot); system id 1 for both.

The receiver parses each datagram on its own (a datagram boundary always resynchronises). Within
a datagram it scans for the MAVLink 2 marker 0xFD and tries a frame there; when that fails it
moves one byte on, so junk that starts with a fake header cannot swallow the valid packets after
it. Frames are filtered by type: pymavlink returns UNKNOWN_<id> for unknown IDs without checking a
CRC, so those are counted in `ignored_types` and scanning moves on by one byte.
"""

from __future__ import annotations

import contextlib
import errno
import math
import socket
from dataclasses import asdict, dataclass

from pymavlink.dialects.v20 import common as mavlink2

from firmware_model import geometry
from firmware_model.interface import ImuSample, VoFix
from wire.errors import WireError

LOOPBACK = "127.0.0.1"
MAVLINK2_MARKER = 0xFD
MAVLINK2_HEADER_LEN = 10
MAVLINK2_CRC_LEN = 2
MAVLINK2_SIGNATURE_LEN = 13
MAVLINK2_MIN_FRAME = MAVLINK2_HEADER_LEN + MAVLINK2_CRC_LEN
HIGHRES_IMU_FIELDS_UPDATED = 0x3F
"""xacc, yacc, zacc, xgyro, ygyro, zgyro."""
MAX_DATAGRAM = 65535
RECEIVE_BUFFER_BYTES = 1024 * 1024
SYSTEM_ID = 1
COMPONENT_ID = mavlink2.MAV_COMP_ID_IMU
"""Sends ATTITUDE, HIGHRES_IMU, VISION_POSITION_ESTIMATE and its own HEARTBEAT."""
VEHICLE_COMPONENT_ID = mavlink2.MAV_COMP_ID_AUTOPILOT1
"""Sends only HEARTBEAT: the testbed as a vehicle for ground stations (QGroundControl makes a
vehicle only from an autopilot component's heartbeat)."""
MAV_TYPE = mavlink2.MAV_TYPE_GROUND_ROVER


class ImuLinkError(WireError, OSError):
    """The IMU link cannot bind or send; the message says what to do."""


def _is_rate(value: float) -> bool:
    return math.isfinite(value) and abs(value) <= geometry.IMU_GYRO_RANGE_RAD_S


def _is_angle(value: float) -> bool:
    return math.isfinite(value) and abs(value) <= geometry.TWO_PI


def _is_site_coord(value: float) -> bool:
    return math.isfinite(value) and abs(value) <= geometry.MAX_SITE_COORD_M


def _check_port(port: int) -> int:
    if not isinstance(port, int) or isinstance(port, bool) or not 1 <= port <= 65535:
        raise ImuLinkError(f"IMU UDP port {port!r} is not a port number (1..65535)")
    return port


class ImuSender:
    """Sends IMU samples and VO fixes to 127.0.0.1:port (the gateway's ImuReceiver)."""

    def __init__(self, port: int) -> None:
        self.address = (LOOPBACK, _check_port(port))
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # Bound before the first sendto, which would otherwise bind it to 0.0.0.0 (every interface).
        self._socket.bind((LOOPBACK, 0))
        self._mav = mavlink2.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self._vehicle_mav = mavlink2.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=VEHICLE_COMPONENT_ID)
        self.sent_imu = 0
        self.sent_vo = 0
        self.sent_heartbeats = 0

    def _send(self, message: mavlink2.MAVLink_message, mav: mavlink2.MAVLink | None = None) -> None:
        mav = mav or self._mav
        self._socket.sendto(message.pack(mav), self.address)
        mav.seq = (mav.seq + 1) % 256

    def send_heartbeat(self) -> None:
        """HEARTBEAT from the vehicle (component 1) and from the IMU component (200), a datagram each."""
        self._send(self._vehicle_mav.heartbeat_encode(
            MAV_TYPE, mavlink2.MAV_AUTOPILOT_GENERIC, 0, 0, mavlink2.MAV_STATE_ACTIVE), self._vehicle_mav)
        self._send(self._mav.heartbeat_encode(
            MAV_TYPE, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE))
        self.sent_heartbeats += 1

    def send_imu(self, sample: ImuSample, yaw_rad: float = 0.0) -> None:
        """Send ATTITUDE then HIGHRES_IMU for one sample (time from sample.time_s, s)."""
        time_usec = round(sample.time_s * 1e6)
        gx, gy, gz = sample.gyro_rad_s
        ax, ay, az = sample.accel_m_s2
        self._send(
            self._mav.attitude_encode(
                (time_usec // 1000) & 0xFFFFFFFF, sample.roll_rad, sample.pitch_rad, yaw_rad, gx, gy, gz
            )
        )
        self._send(
            self._mav.highres_imu_encode(
                time_usec,
                ax,
                ay,
                az,
                gx,
                gy,
                gz,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                HIGHRES_IMU_FIELDS_UPDATED,
            )
        )
        self.sent_imu += 1

    def send_vo_fix(self, fix: VoFix) -> None:
        """Send one VISION_POSITION_ESTIMATE (site frame x, y (m), yaw = heading (rad))."""
        usec = round(fix.time_s * 1e6)
        self._send(
            self._mav.vision_position_estimate_encode(usec, fix.x_m, fix.y_m, 0.0, 0.0, 0.0, fix.heading_rad)
        )
        self.sent_vo += 1

    def send_raw(self, data: bytes) -> None:
        """Send arbitrary bytes as one datagram (tests and fault injection: junk, bad CRC)."""
        self._socket.sendto(data, self.address)

    def close(self) -> None:
        self._socket.close()

    def __enter__(self) -> ImuSender:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


@dataclass
class ImuLinkStats:
    """Receiver counters."""

    datagrams: int = 0
    packets: int = 0
    """MAVLink frames with a good CRC, any type."""
    imu: int = 0
    """HIGHRES_IMU packets turned into ImuSample."""
    attitude: int = 0
    vo: int = 0
    heartbeat: int = 0
    """HEARTBEAT packets (any component)."""
    junk_bytes: int = 0
    """Bytes that were not part of any accepted or CRC-failed frame."""
    bad_crc: int = 0
    """Candidate frames (marker, complete length) whose CRC or header check failed: dropped."""
    ignored_types: int = 0
    """Frames of other message types, including UNKNOWN_<id> (no CRC check possible)."""
    implausible: int = 0
    """Well-formed frames whose values no sensor could send (non-finite; a rate beyond the gyro's full
    scale; roll, pitch or yaw beyond +-2 pi; a VO fix beyond the site): counted and dropped, so a forged
    or corrupted packet cannot spin the heading estimate (one such rate once made it ~1e17 rad)."""

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class ImuReceiver:
    """Binds 127.0.0.1:port; `poll()` returns the ImuSample / VoFix objects received so far.

    With `keep_raw=True` every accepted frame's bytes (good CRC, known type: what a MAVLink tool
    would parse; junk and bad-CRC candidates are counted and never kept) are appended to
    `raw_frames`, oldest first, for the caller to take with `take_raw()` (the gateway logs them).
    """

    raw_frames: list[bytes] | None = None

    def __init__(self, port: int, *, keep_raw: bool = False) -> None:
        self.port = _check_port(port)
        if keep_raw:
            self.raw_frames = []
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._socket.bind((LOOPBACK, self.port))
        except OSError as exc:
            self._socket.close()
            if exc.errno == errno.EADDRINUSE:
                raise ImuLinkError(
                    errno.EADDRINUSE,
                    f"IMU UDP port {LOOPBACK}:{port} is already in use (another gateway running?); "
                    "stop it or choose another --imu udp:127.0.0.1:PORT",
                ) from None
            raise ImuLinkError(
                exc.errno, f"cannot bind the IMU link to {LOOPBACK}:{port}: {exc.strerror}"
            ) from None
        self._socket.setblocking(False)
        with contextlib.suppress(OSError):  # room for a burst while the gateway is busy
            self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        self._mav = mavlink2.MAVLink(None)
        self._attitude_by_ms: dict[int, tuple[float, float]] = {}
        self._latest_attitude: tuple[float, float] = (0.0, 0.0)
        self.stats = ImuLinkStats()

    @property
    def count(self) -> int:
        """IMU packets received so far (SYNC.IMU_COUNT is compared to this mod 256)."""
        return self.stats.imu

    def take_raw(self) -> list[bytes]:
        """The raw frames kept since the last call (empty without keep_raw)."""
        if not self.raw_frames:
            return []
        frames, self.raw_frames = self.raw_frames, []
        return frames

    def fileno(self) -> int:
        """The socket's fd, for select()."""
        return self._socket.fileno()

    def poll(self) -> list[ImuSample | VoFix]:
        """Read every datagram waiting now (never blocks) and return what they carried, oldest first."""
        out: list[ImuSample | VoFix] = []
        while True:
            try:
                data = self._socket.recv(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except ConnectionRefusedError:
                continue
            self.stats.datagrams += 1
            self.feed(data, out)

    def feed(self, data: bytes, out: list[ImuSample | VoFix]) -> None:
        """Parse one datagram's bytes, appending samples and fixes to `out`."""
        n = len(data)
        i = 0
        while i < n:
            j = data.find(MAVLINK2_MARKER, i)
            if j < 0:
                self.stats.junk_bytes += n - i
                return
            self.stats.junk_bytes += j - i
            if n - j < MAVLINK2_MIN_FRAME:
                self.stats.junk_bytes += n - j
                return
            payload_len = data[j + 1]
            signed = data[j + 2] & mavlink2.MAVLINK_IFLAG_SIGNED
            total = MAVLINK2_MIN_FRAME + payload_len + (MAVLINK2_SIGNATURE_LEN if signed else 0)
            if j + total > n:
                self.stats.junk_bytes += 1
                i = j + 1
                continue
            try:
                message = self._mav.decode(bytearray(data[j : j + total]))
            except Exception:  # MAVError (CRC, length, header) or struct errors from pymavlink
                self.stats.bad_crc += 1
                i = j + 1
                continue
            msg_type = message.get_type()
            if msg_type.startswith("UNKNOWN_"):
                self.stats.ignored_types += 1
                i = j + 1
                continue
            self.stats.packets += 1
            if self.raw_frames is not None:
                self.raw_frames.append(bytes(data[j : j + total]))
            i = j + total
            self._accept(message, msg_type, out)

    def _accept(self, message: mavlink2.MAVLink_message, msg_type: str, out: list[ImuSample | VoFix]) -> None:
        if msg_type == "ATTITUDE":
            attitude = (float(message.roll), float(message.pitch))
            if not all(_is_angle(a) for a in attitude):
                self.stats.implausible += 1
                return
            self.stats.attitude += 1
            self._latest_attitude = attitude
            self._attitude_by_ms[int(message.time_boot_ms)] = attitude
            if len(self._attitude_by_ms) > 16:
                del self._attitude_by_ms[next(iter(self._attitude_by_ms))]
        elif msg_type == "HIGHRES_IMU":
            gyro = (float(message.xgyro), float(message.ygyro), float(message.zgyro))
            accel = (float(message.xacc), float(message.yacc), float(message.zacc))
            if not (all(_is_rate(g) for g in gyro) and all(map(math.isfinite, accel))):
                self.stats.implausible += 1
                return
            time_usec = int(message.time_usec)
            roll, pitch = self._attitude_by_ms.pop((time_usec // 1000) & 0xFFFFFFFF, self._latest_attitude)
            self.stats.imu += 1
            out.append(ImuSample(time_s=time_usec * 1e-6, gyro_rad_s=gyro, accel_m_s2=accel,
                                 roll_rad=roll, pitch_rad=pitch))
        elif msg_type == "VISION_POSITION_ESTIMATE":
            x, y, yaw = float(message.x), float(message.y), float(message.yaw)
            if not (all(_is_site_coord(c) for c in (x, y)) and _is_angle(yaw)):
                self.stats.implausible += 1
                return
            self.stats.vo += 1
            out.append(VoFix(time_s=int(message.usec) * 1e-6, x_m=x, y_m=y, heading_rad=yaw))
        elif msg_type == "HEARTBEAT":
            self.stats.heartbeat += 1
        else:
            self.stats.ignored_types += 1

    def close(self) -> None:
        self._socket.close()

    def __enter__(self) -> ImuReceiver:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class MavlinkForward:
    """Forwards MAVLink frames, byte for byte, to a ground station on 127.0.0.1:port (QGroundControl and
    MAVProxy listen on UDP 14550 by default), so it sees the testbed live while the gateway owns the
    IMU link's port. One datagram per frame; a send that fails (nobody listening, a full buffer) is
    counted in `errors` and dropped: the ground station is an observer, never in the control loop."""

    def __init__(self, port: int) -> None:
        self.address = (LOOPBACK, _check_port(port))
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._socket.bind((LOOPBACK, 0))  # before the first sendto, which would bind 0.0.0.0
        self._socket.setblocking(False)
        self.sent = 0
        self.errors = 0

    def send(self, frame: bytes) -> None:
        try:
            self._socket.sendto(frame, self.address)
            self.sent += 1
        except OSError:
            self.errors += 1

    def close(self) -> None:
        self._socket.close()

    def __enter__(self) -> MavlinkForward:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

