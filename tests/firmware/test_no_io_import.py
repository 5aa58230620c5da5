"""The firmware model is pure: importing and running it needs no sockets, files or threads."""

from __future__ import annotations

import subprocess
import sys
import textwrap


def test_package_imports_and_runs_with_sockets_disabled():
    script = textwrap.dedent(
        """
        import socket, threading, builtins

        def refuse(*args, **kwargs):
            raise RuntimeError("I/O attempted")

        socket.socket = refuse
        socket.create_connection = refuse
        threading.Thread.start = refuse
        real_open = builtins.open
        builtins.open = refuse

        import firmware_model, firmware_model.arcs, firmware_model.commands, firmware_model.executive
        import firmware_model.estimation, firmware_model.kinematics, firmware_model.geometry
        import firmware_model.interface, firmware_model.config, firmware_model.motion, firmware_model.runners
        import firmware_model.errors
        from firmware_model.commands import parse_command
        from firmware_model.executive import MobilityModel
        from firmware_model.interface import DriveStatus, ImuSample, Sensors, SteerStatus

        model = MobilityModel()
        assert model.submit(parse_command("ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})).accepted
        drive = tuple(DriveStatus(0.0, 0.0, 0.0) for _ in range(6))
        steer = tuple(SteerStatus(0.0, 0.0) for _ in range(4))
        kinds = []
        for k in range(20):  # the wheels never turn: a drive stall after 1 s
            imu = (ImuSample(k * 0.125, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)),)
            setpoints, events = model.tick(Sensors(k * 0.125, k, drive, steer, imu))
            kinds += [(e.kind, e.reason) for e in events]
        assert ("faulted", "drive_stall") in kinds, kinds
        builtins.open = real_open
        print("pure")
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "pure"
