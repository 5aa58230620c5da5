"""`vstb sim`: run the VSTB emulator as a process (the gateway's counterpart on CAN and MAVLink).

Prints one flushed line `vstb sim ready can=... imu=... zenoh=... clock=... plant=... pid=...` once
the bus, the IMU link and zenoh are up, so launchers can wait for it. SIGINT/SIGTERM stop it cleanly
at a tick boundary. A bad argument or file exits 2 with a message naming it; any other start-up failure
(a bus or a zenoh session that cannot open) exits 1, also naming it.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import sys
import threading

from firmware_model import geometry
from firmware_model.errors import finite_number
from vstb_sim.errors import SimError
from vstb_sim.umbilical import DEFAULT_CABLE_LENGTH_M
from wire.transport import SPEC_HELP

READY_PREFIX = "vstb sim ready"
PLANTS = ("physics", "kinematic")


class SimArgError(SimError, ValueError):
    """A command-line value that cannot be used; the message names the option."""


def _floats(text: str, count: int, option: str, what: str) -> tuple[float, ...]:
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise SimArgError(f"{option} {text!r}: expected {what} (numbers separated by commas)") from None
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise SimArgError(f"{option} {text!r}: expected {what}")
    return values


def parse_imu_spec(spec: str) -> int:
    """The UDP port of `udp:127.0.0.1:PORT` (the IMU link is loopback only)."""
    prefix = "udp:127.0.0.1:"
    if not spec.startswith(prefix):
        raise SimArgError(f"--imu {spec!r}: expected udp:127.0.0.1:PORT (the IMU link is loopback only)")
    try:
        port = int(spec[len(prefix) :])
    except ValueError:
        raise SimArgError(f"--imu {spec!r}: PORT must be a number") from None
    if not 1 <= port <= 65535:
        raise SimArgError(f"--imu {spec!r}: PORT must be in 1..65535")
    return port


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim",
        help="run the VSTB emulator (rover plant + controller nodes on CAN, IMU on MAVLink)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--can", default="auto", metavar="SPEC", help=f"{SPEC_HELP} (default auto)"
    )
    p.add_argument("--netns", default=None, help="namespace for --can auto (else $VSTB_NETNS)")
    p.add_argument("--imu", required=True, metavar="udp:127.0.0.1:PORT", help="the gateway's IMU link")
    p.add_argument(
        "--zenoh", type=int, default=None, metavar="PORT", help="the gateway's zenoh port (truth, control)"
    )
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a zenoh JSON5 config used as given instead of --zenoh (a shared router)")
    p.add_argument("--rig", default=None, metavar="NAME", help="rig name in every zenoh key (default vstb0)")
    p.add_argument("--auth", default=None, metavar="FILE",
                   help="the gateway's --auth file: sign in to zenoh as its first testbed user")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--plant", choices=PLANTS, default="physics")
    p.add_argument(
        "--terrain", default="marsyard", metavar="NAME", help="flat, slope[:DEG], rocks, sand, marsyard"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--terrain-rotation", type=finite_number, default=0.0, metavar="RAD",
                   help="turn the terrain about the site origin (rad, +x toward +y)")
    p.add_argument(
        "--start", default="0,0,0", metavar="X,Y,HEADING", help="start pose, site frame (m, m, rad)"
    )
    p.add_argument("--cable-length", type=finite_number, default=DEFAULT_CABLE_LENGTH_M, metavar="M")
    p.add_argument("--anchor", default="0,0", metavar="X,Y", help="umbilical anchor, site frame (m)")
    p.add_argument("--obstacle", action="append", default=[], metavar="X,Y,R", help="hazard (m), repeatable")
    p.add_argument(
        "--fault", action="append", default=[], metavar="KIND[:NODE]@T_S[+DUR_S]", help="repeatable"
    )
    p.add_argument("--vo-interval", type=finite_number, default=5.0, metavar="S",
                   help="VO fix interval, 0 = off")
    p.add_argument("--imu-rate", type=finite_number, default=geometry.IMU_RATE_HZ, metavar="HZ")
    p.add_argument("--gyro-noise", type=finite_number, default=2e-4, metavar="RAD_S",
                   help="1-sigma per sample")
    p.add_argument("--gyro-bias", default="0,0,0", metavar="X,Y,Z", help="rad/s in RNAV")
    p.add_argument("--accel-noise", type=finite_number, default=0.01, metavar="M_S2")
    p.add_argument("--lockstep-timeout", type=finite_number, default=0.5, metavar="S",
                   help="wall wait for the tick")
    p.add_argument(
        "--physics-step", type=finite_number, default=None, metavar="S", help="pybullet step (default 1/120)"
    )
    p.add_argument("--hazcam-range", type=finite_number, default=4.0, metavar="M")
    p.add_argument(
        "--slip", type=finite_number, default=0.0, metavar="FRACTION", help="kinematic plant: slip everywhere"
    )
    p.add_argument(
        "--sand-slip", type=finite_number, default=0.0, metavar="FRACTION", help="kinematic plant: in sand"
    )
    p.add_argument(
        "--wheel-radius-error", type=finite_number, default=0.0, metavar="FRACTION",
        help="true wheel radius / nominal - 1 (the flight software does not know it)",
    )
    p.add_argument(
        "--steer-offset", default=None, metavar="A,B,C,D",
        help="each corner's true angle minus its encoder's (rad, geometry.STEERED order)",
    )
    p.add_argument("--duration", type=finite_number, default=None, metavar="S",
                   help="stop after this much sim time")
    p.set_defaults(func=run)


def build(args: argparse.Namespace):
    """Validate the arguments and build (plant, EmulatorConfig, FaultSchedule, obstacles, imu port)."""
    from vstb_sim.emulator import (
        SEED_TEXT,
        EmulatorConfig,
        check_fault_time,
        check_obstacle,
        is_seed,
    )
    from vstb_sim.faults import FaultSchedule, parse_fault
    from vstb_sim.sensors import ImuConfig, VoConfig, check_imu_error
    from vstb_sim.terrain import make_terrain
    from vstb_sim.umbilical import Umbilical

    imu_port = parse_imu_spec(args.imu)
    if args.zenoh is not None and not 1 <= args.zenoh <= 65535:
        raise SimArgError(f"--zenoh {args.zenoh}: must be a port in 1..65535")
    if args.zenoh is not None and args.zenoh_config is not None:
        raise SimArgError("give --zenoh PORT or --zenoh-config FILE, not both")
    if not is_seed(args.seed):
        raise SimArgError(f"--seed {args.seed}: must be an integer in {SEED_TEXT}")
    start = _floats(args.start, 3, "--start", "X,Y,HEADING (m, m, rad)")
    anchor = _floats(args.anchor, 2, "--anchor", "X,Y (m)")
    gyro_bias = _floats(args.gyro_bias, 3, "--gyro-bias", "X,Y,Z (rad/s)")
    obstacles = []
    for text in args.obstacle:
        x, y, r = _floats(text, 3, "--obstacle", "X,Y,R (m)")
        try:
            check_obstacle(x, y, r, f"--obstacle {text!r}")
        except ValueError as exc:
            raise SimArgError(str(exc)) from None
        obstacles.append((x, y, r))
    if args.duration is not None and not args.duration > 0:
        raise SimArgError(f"--duration {args.duration}: must be > 0 s")
    for option, field, value in (
        ("--gyro-noise", "gyro_noise_rad_s", args.gyro_noise),
        ("--gyro-bias", "gyro_bias_rad_s", gyro_bias),
        ("--accel-noise", "accel_noise_m_s2", args.accel_noise),
    ):
        try:
            check_imu_error(field, value, what=option)
        except ValueError as exc:
            raise SimArgError(str(exc)) from None
    try:
        faults = FaultSchedule([parse_fault(f) for f in args.fault])
        terrain = make_terrain(args.terrain, seed=args.seed).rotated(args.terrain_rotation)
        umbilical = Umbilical(anchor_x_m=anchor[0], anchor_y_m=anchor[1], length_m=args.cable_length)
        config = EmulatorConfig(
            clock=args.clock,
            lockstep_timeout_s=args.lockstep_timeout,
            seed=args.seed,
            imu=ImuConfig(
                rate_hz=args.imu_rate,
                gyro_noise_rad_s=args.gyro_noise,
                gyro_bias_rad_s=gyro_bias,  # type: ignore[arg-type]
                accel_noise_m_s2=args.accel_noise,
            ),
            vo=VoConfig(interval_s=args.vo_interval),
            hazcam_range_m=args.hazcam_range,
        )
    except ValueError as exc:
        raise SimArgError(str(exc)) from None
    for text, fault in zip(args.fault, faults.faults, strict=True):
        try:
            check_fault_time(fault)
        except ValueError as exc:
            raise SimArgError(f"--fault {text!r}: {exc}") from None
    if umbilical.distance_m(start[0], start[1]) > umbilical.length_m:
        raise SimArgError(
            f"--start {args.start} is beyond the cable ({args.cable_length} m) from --anchor {args.anchor}"
        )
    hazards = [(r.x_m, r.y_m, r.radius_m) for r in terrain.hazard_rocks()]
    if args.plant == "physics" and (args.slip or args.sand_slip):
        raise SimArgError(
            "--slip/--sand-slip are for --plant kinematic: the physics plant's slip comes out of its contact "
            "(terrain friction, sand resistance), and a fixed slip fraction has no honest counterpart there "
            "(less friction slips a wheel only where traction runs out, on slopes and in sand, not on firm "
            "flat ground)")
    steer_offset = (
        _floats(args.steer_offset, len(geometry.STEERED), "--steer-offset", "one angle per corner (rad)")
        if args.steer_offset is not None else (0.0,) * len(geometry.STEERED)
    )
    if args.plant == "physics":
        from vstb_sim.kinematic import check_calibration
        from vstb_sim.physics import DEFAULT_PHYSICS_STEP_S, PhysicsPlant

        step = DEFAULT_PHYSICS_STEP_S if args.physics_step is None else args.physics_step
        try:
            check_calibration("PhysicsPlant", args.wheel_radius_error, steer_offset)
        except ValueError as exc:
            raise SimArgError(str(exc)) from None
        try:
            plant = PhysicsPlant(terrain, start=start, umbilical=umbilical, physics_step_s=step,  # type: ignore[arg-type]
                                 wheel_radius_error=args.wheel_radius_error, steer_offset_rad=steer_offset)
        except ValueError as exc:
            raise SimArgError(f"--physics-step {args.physics_step}: {exc}") from None
        if abs(round(config.tick_s / step) * step - config.tick_s) > 1e-9:
            plant.close()
            raise SimArgError(
                f"--physics-step {step}: must divide the {config.tick_s} s tick into whole steps"
            )
    else:
        from vstb_sim.kinematic import KinematicPlant

        try:
            plant = KinematicPlant(
                terrain,
                start=start,
                umbilical=umbilical,
                slip=args.slip,
                sand_slip=args.sand_slip,  # type: ignore[arg-type]
                wheel_radius_error=args.wheel_radius_error,
                steer_offset_rad=steer_offset,
            )
        except ValueError as exc:
            raise SimArgError(str(exc)) from None
    return plant, config, faults, hazards + obstacles, imu_port


class PlantBuilder:
    """The emulator's plant factory for a `reset`: the plant `build` makes from the same arguments, at
    another start pose. The terrain is the one drawn from --seed (its hazards are the emulator's start
    obstacles, so they stay true); a reset's seed reseeds the sensors, in the emulator."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.start = _floats(args.start, 3, "--start", "X,Y,HEADING (m, m, rad)")
        """The start pose a reset returns to when it names none (m, m, rad)."""

    def __call__(self, start: tuple[float, float, float], seed: int):
        args = argparse.Namespace(**vars(self.args))
        args.start = ",".join(repr(float(v)) for v in start)  # repr: the exact float back
        return build(args)[0]  # SimArgError (a ValueError) for a start it cannot take

    def run_start(self, start: tuple[float, float, float], seed: int, params: dict):
        """(plant, obstacles, ImuConfig) of a reset that carries plant parameters (`RESET_PLANT_FIELDS`):
        what `build` makes from these arguments with those fields in place of their options, so a reset
        begins exactly the run a fresh emulator started with them would. SimArgError names a bad field."""
        args = argparse.Namespace(**vars(self.args))
        args.start = ",".join(repr(float(v)) for v in start)
        for name, value in params.items():
            if name not in RESET_PLANT_FIELDS:
                raise SimArgError(f"reset: unknown plant field {name!r}: use {', '.join(RESET_PLANT_FIELDS)}")
            option, kind = RESET_PLANT_FIELDS[name]
            setattr(args, option, _reset_value(name, value, kind))
        try:
            plant, config, _faults, obstacles, _port = build(args)
        except SimArgError as exc:
            raise SimArgError(f"reset: plant {', '.join(sorted(params))}: {exc}") from None
        return plant, obstacles, config.imu


RESET_PLANT_FIELDS: dict[str, tuple[str, str | int]] = {
    "terrain": ("terrain", "text"),
    "terrain_seed": ("seed", "seed"),
    "terrain_rotation_rad": ("terrain_rotation", "number"),
    "cable_length_m": ("cable_length", "number"),
    "slip": ("slip", "number"),
    "sand_slip": ("sand_slip", "number"),
    "wheel_radius_error": ("wheel_radius_error", "number"),
    "steer_offset_rad": ("steer_offset", len(geometry.STEERED)),
    "gyro_bias_rad_s": ("gyro_bias", 3),
    "gyro_noise_rad_s": ("gyro_noise", "number"),
}
"""A reset's `plant` fields: each stands for one option of `vstb sim` (its attribute here) and is a
text, a seed (an integer in emulator.SEED_RANGE), a number, or that many numbers (a list). The rest of
a run comes from the command line."""


def _reset_value(name: str, value: object, kind: str | int) -> object:
    """A reset field as its option's value (numbers exact: lists become repr-joined text)."""
    from firmware_model.errors import quote
    from vstb_sim.emulator import SEED_TEXT, is_seed

    def number(v: object) -> float:
        try:
            ok = not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(float(v))
        except OverflowError:  # an integer too large for a float
            ok = False
        if not ok:
            raise SimArgError(f"reset: plant field {name!r} must be a finite number, got {quote(v)}")
        return float(v)  # type: ignore[arg-type]

    if kind == "text":
        if not isinstance(value, str):
            raise SimArgError(f"reset: plant field {name!r} must be a text, got {quote(value)}")
        return value
    if kind == "seed":
        if not is_seed(value):
            raise SimArgError(
                f"reset: plant field {name!r} must be an integer in {SEED_TEXT}, got {quote(value)}")
        return value
    if kind == "number":
        return number(value)
    if not isinstance(value, list | tuple) or len(value) != kind:
        raise SimArgError(f"reset: plant field {name!r} must be a list of {kind} numbers, got {quote(value)}")
    return ",".join(repr(number(v)) for v in value)


def _crash(code: int) -> None:
    os.write(2, b"vstb sim: injected crash: exiting now\n")
    os._exit(code)


def run(args: argparse.Namespace) -> int:
    from vstb_sim.emulator import Emulator
    from wire.imu_link import ImuSender
    from wire.transport import open_bus, resolve_spec
    from wire.zenoh_config import ZenohConfigError, load_config_file

    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with contextlib.ExitStack() as cleanup:
            try:
                plant, config, faults, obstacles, imu_port = build(args)
                if args.zenoh_config is not None:
                    try:  # an unusable config file is a usage error; a session that cannot open is not
                        load_config_file(args.zenoh_config)
                    except ZenohConfigError as exc:
                        raise SimArgError(str(exc)) from exc
                cleanup.callback(plant.close)
                can_spec = resolve_spec(args.can, netns=args.netns)
                bus = open_bus(can_spec)
                cleanup.callback(bus.shutdown)
                imu = ImuSender(imu_port)
                cleanup.callback(imu.close)
                emulator = Emulator(
                    plant, bus, config=config, imu_link=imu, faults=faults, obstacles=obstacles, crash=_crash,
                    plant_factory=PlantBuilder(args),
                )
                if args.zenoh is not None or args.zenoh_config is not None:
                    from vstb_sim.zenoh_io import SimZenoh
                    from wire.keys import DEFAULT_RIG, RigKeys
                    from wire.zenoh_auth import AuthFile

                    credential = AuthFile.load(args.auth).first("testbed") if args.auth else None
                    ground = SimZenoh(emulator, args.zenoh, RigKeys(args.rig or DEFAULT_RIG), credential,
                                      args.zenoh_config)
                    cleanup.callback(ground.close)
            except (ValueError, TypeError) as exc:  # a bad option or file (SimArgError, BusSpecError): exit 2
                print(f"vstb sim: error: {exc}", file=sys.stderr, flush=True)
                return 2
            except Exception as exc:  # every other startup failure: name it, exit 1, close what was opened
                print(f"vstb sim: error: {exc}", file=sys.stderr, flush=True)
                return 1
            print(
                f"{READY_PREFIX} can={can_spec} imu=udp:127.0.0.1:{imu_port} zenoh={args.zenoh} "
                f"clock={args.clock} plant={args.plant} terrain={args.terrain} seed={args.seed} "
                f"pid={os.getpid()}",
                flush=True,
            )
            max_ticks = None if args.duration is None else round(args.duration / config.tick_s)
            emulator.run(stop, max_ticks=max_ticks)
            s = emulator.stats
            print(
                f"vstb sim: stopped at tick {emulator.tick} (t={emulator.time_s:.3f} s): "
                f"{s.frames_tx} frames sent, {s.frames_rx} received, {s.missed_ticks} ticks unanswered, "
                f"decode {emulator.codec.stats.as_dict()}",
                file=sys.stderr,
                flush=True,
            )
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
