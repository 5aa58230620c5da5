"""`vstb gateway`: the gateway process (CAN + MAVLink <-> model <-> zenoh, recorded to MCAP).

Prints one flushed line `vstb gateway ready can=... imu=... zenoh=... log=... clock=...` once the
bus, the IMU socket and zenoh are up; SIGINT or SIGTERM stops it cleanly (stop setpoints on the
bus, the MCAP closed with its summary) and exit status 0. A startup error prints
`vstb gateway: error: ...` naming what was wrong and exits 2 for a bad option (usage) or 1 for
anything the machine refused (a taken port, an adapter that cannot be opened), like a tick loop that
ends unexpectedly.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from firmware_model.errors import finite_number
from gateway.errors import GatewayError
from gateway.ground import DEFAULT_AUTHORITY_TIMEOUT_S, Authority, GroundServer
from gateway.tick import DEFAULT_IMU_WAIT_S, DEFAULT_SILENCE_S, Gateway, GatewayConfig
from logs.paths import check_out_dir, check_out_file
from logs.recorder import Recorder
from wire.keys import DEFAULT_RIG
from wire.transport import SPEC_HELP

READY_PREFIX = "vstb gateway ready"


class GatewayArgError(GatewayError, ValueError):
    """A command-line value that cannot be used; the message names the option."""


def parse_imu_spec(spec: str, option: str = "--imu") -> int:
    """The UDP port of `udp:127.0.0.1:PORT` (the MAVLink links are loopback only)."""
    scheme, _, rest = spec.partition(":")
    host, _, port_text = rest.rpartition(":")
    if scheme != "udp" or host != "127.0.0.1" or not port_text.isdigit():
        raise GatewayArgError(f"{option} {spec!r}: expected udp:127.0.0.1:PORT (MAVLink stays on loopback)")
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise GatewayArgError(f"{option} {spec!r}: port {port} is not in 1..65535")
    return port


def log_file_for(log: str) -> Path:
    """The MCAP path for `--log`: a .mcap path is used as is, anything else is a folder for a new file;
    GatewayArgError naming --log when that path cannot be written (a file where a folder is wanted)."""
    path = Path(log)
    if path.suffix == ".mcap":
        return check_out_file(path, "--log", GatewayArgError)
    check_out_dir(path, "--log", GatewayArgError)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    return path / f"gateway-{stamp}-{os.getpid()}.mcap"


def parse_start(text: str) -> tuple[float, float, float]:
    """`X,Y,HEADING` (site frame: m, m, rad) -> a tuple; GatewayArgError naming the option."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise GatewayArgError(f"--start {text!r}: expected X,Y,HEADING (m, m, rad)") from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise GatewayArgError(f"--start {text!r}: expected three finite numbers X,Y,HEADING (m, m, rad)")
    return values  # type: ignore[return-value]


def make_model(start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Any:
    """The mobility model, starting its estimate at `start_pose` (site frame, m, m, rad)."""
    from firmware_model.executive import MobilityModel, ModelConfig
    from wire.codec import STEER_WEAR_BACKLASH_RAD

    return MobilityModel(ModelConfig(start_pose=start_pose, steer_wear_backlash_rad=STEER_WEAR_BACKLASH_RAD))


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "gateway",
        help="run the gateway: CAN and MAVLink to the testbed, zenoh to the ground, MCAP log",
        description="Run the gateway process (see docs/gateway.md).",
    )
    parser.add_argument("--can", default="auto", metavar="SPEC", help=f"{SPEC_HELP} (default auto)")
    parser.add_argument("--netns", default=None, help="namespace for --can auto (else $VSTB_NETNS)")
    parser.add_argument("--imu", required=True, metavar="udp:127.0.0.1:PORT", help="IMU link to listen on")
    parser.add_argument("--zenoh", type=int, metavar="PORT",
                        help="zenoh port to listen on (tcp/127.0.0.1:PORT); or give --zenoh-config")
    parser.add_argument("--zenoh-config", metavar="FILE", default=None,
                        help="a zenoh JSON5 config used as given instead of the loopback router "
                             "(e.g. a client of a shared zenohd); see README 'Shared zenoh router'")
    parser.add_argument("--rig", default=DEFAULT_RIG, metavar="NAME",
                        help=f"rig name in every zenoh key, vstb/NAME/... (default {DEFAULT_RIG})")
    parser.add_argument("--auth", metavar="FILE", default=None,
                        help="USER:PASSWORD:ROLE lines: the router requires zenoh usrpwd sign-in and "
                             "applies the roles' access control (README 'Authentication')")
    parser.add_argument("--log", required=True, metavar="DIR",
                        help="folder for this run's MCAP (or a path ending in .mcap)")
    parser.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep: tick on SYNC; realtime: tick on the gateway's own timer (hardware)")
    parser.add_argument("--authority-timeout", type=finite_number, default=DEFAULT_AUTHORITY_TIMEOUT_S,
                        metavar="S",
                        help="wall seconds of holder silence before command authority expires")
    parser.add_argument("--silence", type=finite_number, default=DEFAULT_SILENCE_S, metavar="S",
                        help="wall seconds without SYNC/status before all motion is stopped")
    parser.add_argument("--start", default="0,0,0", metavar="X,Y,HEADING",
                        help="where the rover starts, site frame (m, m, rad): the estimate's initial pose")
    parser.add_argument("--imu-wait", type=finite_number, default=DEFAULT_IMU_WAIT_S, metavar="S",
                        help="wall seconds to wait for the IMU packet a SYNC announces")
    parser.add_argument("--mavlink-forward", metavar="udp:127.0.0.1:PORT", default=None,
                        help="forward every MAVLink frame of the IMU link to a ground station on this "
                             "loopback port (QGroundControl and MAVProxy listen on 14550)")
    parser.add_argument("--foxglove-mcap", action="store_true",
                        help="when the log closes, also write its Foxglove view LOG.foxglove.mcap (testbed "
                             "time, scene, one channel per DBC message; docs/logs.md); costs time at exit")
    parser.add_argument("--pace", action="store_true",
                        help="lockstep: start paced, holding the first tick until the authority holder "
                             "advances the clock or turns pace off (repeatable campaigns)")
    parser.add_argument("--record-decoded", action="store_true",
                        help="also write /can/decoded (every frame as JSON) into the MCAP; off by default: "
                             "it costs the tick, and vstb review decodes the raw /can frames itself")
    parser.set_defaults(func=run)


GIL_SWITCH_INTERVAL_S = 0.001
"""The tick thread and the MCAP writer thread share the GIL; at Python's default 5 ms a busy writer
can hold a SYNC up to 5 ms per hand-off. Much shorter (0.5 ms) cost throughput when the machine was
overloaded (more hand-offs, each waiting for a CPU), so 1 ms."""


def run(args: argparse.Namespace) -> int:
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with contextlib.ExitStack() as cleanup:
            try:
                gateway, ready = _start(args, cleanup)
            except GatewayArgError as exc:  # a bad option: usage, exit 2
                print(f"vstb gateway: error: {exc}", file=sys.stderr, flush=True)
                return 2
            except Exception as exc:  # every other startup failure: name it, exit 1, close what was opened
                print(f"vstb gateway: error: {exc}", file=sys.stderr, flush=True)
                return 1
            print(ready, flush=True)
            while not stop.wait(0.2):
                if not gateway.running:
                    print("vstb gateway: error: the tick loop ended unexpectedly", file=sys.stderr,
                          flush=True)
                    return 1
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _start(args: argparse.Namespace, cleanup: contextlib.ExitStack) -> tuple[Gateway, str]:
    from wire.imu_link import ImuReceiver
    from wire.keys import KeyNameError, RigKeys
    from wire.transport import BusSpecError, open_bus, parse_spec, receive_buffer, resolve_spec
    from wire.zenoh_auth import AuthFile, AuthFileError
    from wire.zenoh_config import ZenohConfigError, load_config_file, open_session

    for option, value in (("--authority-timeout", args.authority_timeout), ("--silence", args.silence),
                          ("--imu-wait", args.imu_wait)):
        if not (math.isfinite(value) and value > 0):  # nan passed `<= 0`, and authority never expired
            raise GatewayArgError(f"{option} {value}: must be a finite number of seconds > 0")
    if (args.zenoh is None) == (args.zenoh_config is None):
        raise GatewayArgError("give --zenoh PORT (the loopback router) or --zenoh-config FILE, not both")
    if args.zenoh is not None and not 1 <= args.zenoh <= 65535:
        raise GatewayArgError(f"--zenoh {args.zenoh}: must be a port in 1..65535")
    try:  # a bad rig name, auth file or zenoh config file is a usage error (exit 2)
        keys = RigKeys(args.rig)
        auth = AuthFile.load(args.auth) if args.auth is not None else None
        if args.zenoh_config is not None:
            if auth is not None:
                raise ZenohConfigError("--zenoh-config and --auth do not mix: put transport.auth in the "
                                       "zenoh config file")
            load_config_file(args.zenoh_config)
    except (KeyNameError, AuthFileError, ZenohConfigError) as exc:
        raise GatewayArgError(str(exc)) from exc
    imu_port = parse_imu_spec(args.imu)
    forward_port = parse_imu_spec(args.mavlink_forward, "--mavlink-forward") if args.mavlink_forward else None
    if forward_port == imu_port:
        raise GatewayArgError(f"--mavlink-forward {args.mavlink_forward}: that is the IMU link's own port")
    start_pose = parse_start(args.start)
    config = GatewayConfig(clock=args.clock, silence_s=args.silence, imu_wait_s=args.imu_wait,
                           pace=args.pace, record_decoded=args.record_decoded)
    can_spec = resolve_spec(args.can, netns=args.netns)
    try:
        parse_spec(can_spec)
    except BusSpecError as exc:
        raise GatewayArgError(f"--can: {exc}") from exc
    log_path = log_file_for(args.log)

    bus = open_bus(can_spec)
    cleanup.callback(bus.shutdown)
    buffer = receive_buffer(bus)
    if buffer is not None:  # the size the kernel gave: frames beyond it are lost while the tick is starved
        print(f"vstb gateway: {buffer.describe()}", file=sys.stderr, flush=True)
    imu = ImuReceiver(imu_port, keep_raw=True)  # raw frames go to /mavlink/raw
    cleanup.callback(imu.close)
    session = open_session(listen_port=args.zenoh, auth=auth, keys=keys, config_file=args.zenoh_config)
    cleanup.callback(session.close)
    # The MCAP only once the bus, the IMU port and zenoh are open: a start-up error leaves no empty log;
    # one after this point (the ground server, the tick thread) deletes it again.
    up = threading.Event()
    recorder = Recorder(log_path, metadata={"can": can_spec, "imu": args.imu,
                                            "zenoh": str(args.zenoh or args.zenoh_config), "rig": keys.rig,
                                            "clock": args.clock, "pid": str(os.getpid()),
                                            "can_decoded": "on" if args.record_decoded else "off"})
    from logs.foxglove_offline import contract_files  # here: the SDK loads only for a gateway

    for name, media_type, data in contract_files():  # the DBC and the URDF, written at close
        recorder.attach_at_close(name, media_type, data)
    cleanup.callback(_close_recorder, recorder, up, args.foxglove_mcap)
    model = make_model(start_pose)
    gateway = Gateway(bus, imu, model, recorder=recorder, config=config)
    if forward_port is not None:
        from wire.imu_link import MavlinkForward

        forward = MavlinkForward(forward_port)
        cleanup.callback(forward.close)
        gateway.mavlink_forward = forward.send
    ground = GroundServer(session, gateway, Authority(args.authority_timeout), keys)
    cleanup.callback(ground.close)
    gateway.publisher = ground
    gateway.start()
    cleanup.callback(gateway.stop)
    up.set()
    zenoh = args.zenoh if args.zenoh is not None else args.zenoh_config
    ready = (f"{READY_PREFIX} can={can_spec} imu=udp:127.0.0.1:{imu_port} zenoh={zenoh} rig={keys.rig} "
             f"auth={'on' if auth else 'off'} log={log_path} clock={args.clock} pid={os.getpid()}")
    return gateway, ready


def _close_recorder(recorder: Recorder, up: threading.Event, foxglove_mcap: bool = False) -> None:
    stats = recorder.close()
    if not up.is_set():
        recorder.path.unlink(missing_ok=True)
        print(f"vstb gateway: log {recorder.path} deleted: the gateway did not come up", file=sys.stderr,
              flush=True)
        return
    print(f"vstb gateway: log {recorder.path} closed: {stats.written} records written, "
          f"{stats.dropped} dropped", file=sys.stderr, flush=True)
    if foxglove_mcap:  # after the log is closed: nothing of this runs in the tick
        from logs.foxglove_offline import derive_foxglove

        try:
            result = derive_foxglove(recorder.path)
        except Exception as exc:  # the raw log is complete either way: say why there is no view
            print(f"vstb gateway: no Foxglove view of {recorder.path}: {exc}", file=sys.stderr, flush=True)
            return
        print(f"vstb gateway: Foxglove view {result.path}: {sum(result.messages.values())} messages in "
              f"{result.seconds:.1f} s", file=sys.stderr, flush=True)
