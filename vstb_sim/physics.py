"""The physics plant: a pybullet rocker-bogie rover on a seeded terrain (DIRECT mode only).

The rover is vstb_sim/rover.urdf (generated from geometry.py). The two rockers are coupled by a gear
constraint of ratio -1 through the chassis (the differential), so the body pitches at the mean of the
rockers. Drive joints are velocity-controlled at the rate the shared drive actuator allows, with a
torque limit; steer joints are position-controlled along the shared steer actuator's slew. Sand is a
per-wheel change: the wheel's friction drops and a compaction resistance acts against its motion.
The taut umbilical pulls the chassis toward the anchor with a stiff spring.

Two calibration errors the flight software never sees, as on the kinematic plant: `steer_offset_rad`
(each corner's steer joint stands that much off the angle its encoder reports: the joint's target is
the actuator's angle plus the offset, the reported angle the joint's minus it) and `wheel_radius_error`
(each wheel rolls like one of `(1 + error)` times the nominal radius: its joint turns `1 + error` times
the rate its encoder reports, on the nominal collision wheel, with the torque that radius needs; the
ride height stays the nominal wheel's, `error * radius` off: under 4 mm at 1.5 %). Slip is not a
parameter here: it comes out of the contact (terrain friction, sand resistance).

pybullet's world here is z up with y to the left; the site frame is z down with y to the right.
`_to_site` turns one into the other (a half turn about x), at the boundary and nowhere else.
"""

from __future__ import annotations

import math

import pybullet
from pybullet_utils import bullet_client

from firmware_model import geometry
from vstb_sim.actuators import ActuatorBank, ActuatorLimits
from vstb_sim.errors import SimInputError
from vstb_sim.kinematic import check_calibration
from vstb_sim.plant import (
    GRAVITY_M_S2,
    PlantBase,
    PlantState,
    longitudinal_slip,
    site_to_body,
    specific_force_body,
)
from vstb_sim.terrain import Terrain, fit_stance, make_terrain
from vstb_sim.umbilical import Umbilical
from vstb_sim.urdf import URDF_PATH, JointNames

DEFAULT_PHYSICS_STEP_S = 1.0 / 120.0
"""Chosen by measurement (docs/vstb_sim.md): 1/120 s keeps the 1 m and turn-in-place checks inside
their tolerances at half the cost of 1/240 s."""
DRIVE_TORQUE_LIMIT_NM = 300.0
STEER_TORQUE_LIMIT_NM = 400.0
STALL_TORQUE_NM = 2000.0
"""Holding torque of a mechanically locked actuator (fault injection)."""
WHEEL_FRICTION = 1.0
WHEEL_SPINNING_FRICTION = 0.05
"""Torsional friction of the wheel contact (a real tyre's patch resists spinning about the normal).
Without it Bullet lets a parked, steered rover creep about its wheels' contact points (5 cm in 8 s
after a tight arc); with it the creep is a few mm, and the turn in place is unchanged."""
RATE_TRIM_GAIN_PER_S = 3.0
RATE_TRIM_MAX = 0.6
"""Common-mode integral trim of the drive rate loop: gain (1/s) and bound (fraction of the rate)."""
WHEEL_TRIM_LIMIT_RAD_S = 0.01
"""Bound of the per-wheel integral trim (rad/s): above ~0.02 the wheels fight in a turn in place."""
BRAKE_POSITION_GAIN = 0.2
SPAWN_CLEARANCE_M = 0.01
PARK_SPEED_M_S = 0.002
PARK_FORCE_N = 1e6
STEER_POSITION_GAIN = 0.3
BRAKE_TORQUE_NM = 2000.0
"""Holding torque of a braked wheel (N m): well above what the suspension's internal forces reach."""
CABLE_WATCH_M = 0.5
"""Within this distance of the cable length the spring is evaluated every physics step (m)."""
HEIGHTFIELD_CELL_M = 0.5


def _cross(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _mat_t_mul(a: list[list[float]], b: list[list[float]]) -> list[list[float]]:
    """a transposed times b (3x3)."""
    return [[sum(a[k][i] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def _rotation_vector(r: list[list[float]]) -> tuple[float, float, float]:
    """Axis times angle (rad) of rotation matrix r."""
    cos_angle = max(-1.0, min(1.0, 0.5 * (r[0][0] + r[1][1] + r[2][2] - 1.0)))
    angle = math.acos(cos_angle)
    v = (r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1])
    scale = 0.5 if angle < 1e-6 else angle / (2.0 * math.sin(angle))
    return (v[0] * scale, v[1] * scale, v[2] * scale)


def _to_site(v: tuple[float, float, float]) -> tuple[float, float, float]:
    """pybullet world (x, y left, z up) to site (x, y right, z down); also body URDF to RNAV."""
    return (v[0], -v[1], -v[2])


class PhysicsPlant(PlantBase):
    """The pybullet rover. Use one instance per run; `close()` disconnects its physics server."""

    def __init__(
        self,
        terrain: Terrain | None = None,
        *,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        umbilical: Umbilical | None = None,
        limits: ActuatorLimits | None = None,
        physics_step_s: float = DEFAULT_PHYSICS_STEP_S,
        solver_iterations: int = 30,
        extra_rocks: tuple[tuple[float, float, float, float], ...] = (),
        obstacles: tuple[tuple[float, float, float], ...] = (),
        settle_s: float = 1.0,
        wheel_radius_error: float = 0.0,
        steer_offset_rad: tuple[float, ...] = (0.0,) * len(geometry.STEERED),
    ) -> None:
        if not (0.0 < physics_step_s <= 0.02):
            raise SimInputError(f"physics_step_s must be in (0, 0.02] s, got {physics_step_s!r}")
        check_calibration("PhysicsPlant", wheel_radius_error, steer_offset_rad)
        self._wheel_scale = 1.0 + wheel_radius_error
        """Joint rate per encoder rate: the nominal collision wheel rolls as the true one does."""
        self._steer_offset = tuple(float(v) for v in steer_offset_rad)
        """Per corner (geometry.STEERED order): the joint's angle minus the encoder's (rad)."""
        self.terrain = terrain or make_terrain("flat")
        self.umbilical = umbilical or Umbilical()
        self.actuators = ActuatorBank(limits or ActuatorLimits())
        self.physics_step_s = physics_step_s
        self._client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        c = self._client
        c.resetSimulation()
        c.setGravity(0, 0, -GRAVITY_M_S2)
        c.setTimeStep(physics_step_s)
        c.setPhysicsEngineParameter(numSolverIterations=solver_iterations, deterministicOverlappingPairs=1)
        self._ground_ids: list[int] = []
        self._build_ground(extra_rocks, obstacles)
        self._rover = self._load_rover(start)
        self._t = 0.0
        self._last_velocity_site = (0.0, 0.0, 0.0)
        self._tension = 0.0
        self._in_sand = [False] * 6
        self._wheel_angle_zero = [0.0] * 6
        self._cable_active = True
        zero6, zero4 = (0.0,) * 6, (0.0,) * 4
        steps = int(round(settle_s / physics_step_s))
        for _ in range(steps):  # let the suspension settle on the ground before t = 0
            self._substep(zero6, zero4)
        self._parking_allowed = True
        self._wheel_angle_zero = [s[0] for s in c.getJointStates(self._rover, self._drive_idx)]
        self._t = 0.0
        self._state = self._read_state(0.0, (0.0, 0.0, 0.0), self._last_velocity_site)

    # -- construction --------------------------------------------------------------------------------
    def _build_ground(self, extra_rocks, obstacles) -> None:
        c, t = self._client, self.terrain
        if t.undulations:
            n = int(t.extent_m / HEIGHTFIELD_CELL_M) + 1
            half = 0.5 * (n - 1) * HEIGHTFIELD_CELL_M
            heights = []
            for j in range(n):  # rows along pybullet y, columns along x
                y_pb = -half + j * HEIGHTFIELD_CELL_M
                for i in range(n):
                    x_pb = -half + i * HEIGHTFIELD_CELL_M
                    heights.append(t.ground_elevation_m(x_pb, -y_pb))
            shape = c.createCollisionShape(
                pybullet.GEOM_HEIGHTFIELD,
                meshScale=[HEIGHTFIELD_CELL_M, HEIGHTFIELD_CELL_M, 1.0],
                heightfieldData=heights,
                numHeightfieldRows=n,
                numHeightfieldColumns=n,
            )
            # Bullet centres a heightfield between its lowest and highest point
            z_mid = 0.5 * (min(heights) + max(heights))
            ground = c.createMultiBody(0, shape, basePosition=[0, 0, z_mid])
        else:
            a = t.slope_azimuth_rad  # uphill (cos a, sin a) in the site frame, (cos a, -sin a) here
            normal = [-math.sin(t.slope_rad) * math.cos(a), math.sin(t.slope_rad) * math.sin(a),
                      math.cos(t.slope_rad)]
            shape = c.createCollisionShape(pybullet.GEOM_PLANE, planeNormal=normal)
            ground = c.createMultiBody(0, shape)
        c.changeDynamics(ground, -1, lateralFriction=t.ground_friction)
        self._ground_ids.append(ground)
        rocks = [(r.x_m, r.y_m, r.radius_m, r.protrusion_m) for r in t.rocks] + list(extra_rocks)
        for x, y, radius, protrusion in rocks:
            sphere = c.createCollisionShape(pybullet.GEOM_SPHERE, radius=radius)
            z = t.ground_elevation_m(x, y) + protrusion - radius
            body = c.createMultiBody(0, sphere, basePosition=[x, -y, z])
            c.changeDynamics(body, -1, lateralFriction=t.ground_friction)
            self._ground_ids.append(body)
        for x, y, radius in obstacles:
            self.add_obstacle(x, y, radius)

    def _load_rover(self, start: tuple[float, float, float]) -> int:
        c, t = self._client, self.terrain
        x, y, heading = start
        # stand it on the plane fitted under its wheels, just above, so it settles without sliding
        h0, roll, pitch = fit_stance(
            t, x, y, heading, tuple(geometry.WHEEL_POSITION_M[w] for w in geometry.WHEELS)
        )
        orientation = c.getQuaternionFromEuler([roll, -pitch, -heading])  # site ZYX -> pybullet (C R C)
        ground_z = h0 + SPAWN_CLEARANCE_M
        rover = c.loadURDF(
            str(URDF_PATH),
            basePosition=[x, -y, ground_z],
            baseOrientation=orientation,
            flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
        )
        names = JointNames()
        index = {c.getJointInfo(rover, i)[1].decode(): i for i in range(c.getNumJoints(rover))}
        self._drive_idx = [index[n] for n in names.drive]
        self._steer_idx = [index[n] for n in names.steer]
        passive = [index[n] for n in names.rocker + names.bogie]
        c.setJointMotorControlArray(rover, passive, pybullet.VELOCITY_CONTROL, forces=[0.0] * len(passive))
        gear = c.createConstraint(
            rover,
            index["rocker_L"],
            rover,
            index["rocker_R"],
            jointType=pybullet.JOINT_GEAR,
            jointAxis=[0, 1, 0],
            parentFramePosition=[0, 0, 0],
            childFramePosition=[0, 0, 0],
        )
        # pybullet's gear ratio sign convention: a positive ratio turns the joints in opposite senses
        c.changeConstraint(gear, gearRatio=1.0, maxForce=1e6, erp=0.2)
        for link in range(-1, c.getNumJoints(rover)):
            c.changeDynamics(rover, link, linearDamping=0.0, angularDamping=0.0)
        for i in self._drive_idx:
            c.changeDynamics(
                rover,
                i,
                lateralFriction=WHEEL_FRICTION,
                rollingFriction=0.0,
                spinningFriction=WHEEL_SPINNING_FRICTION,
            )
        self._com_offset = c.getDynamicsInfo(rover, -1)[3]
        self._rate_trim = 0.0
        self._brake_angle: list[float | None] = [None] * 6
        self._wheel_trim = [0.0] * 6
        self._last_drive_targets: tuple | None = None
        self._park_constraint: int | None = None
        self._parking_allowed = False
        self._last_steer_targets: tuple | None = None
        return rover

    # -- Plant protocol ------------------------------------------------------------------------------
    def add_obstacle(self, x_m: float, y_m: float, radius_m: float) -> None:
        """A static 1 m tall cylinder at (x, y) in the site frame: the rover hits it if it drives on."""
        c = self._client
        cyl = c.createCollisionShape(pybullet.GEOM_CYLINDER, radius=radius_m, height=1.0)
        z = self.terrain.ground_elevation_m(x_m, y_m) + 0.5
        self._ground_ids.append(c.createMultiBody(0, cyl, basePosition=[x_m, -y_m, z]))

    def close(self) -> None:
        if self._client is not None:
            self._client.disconnect()
            self._client = None  # type: ignore[assignment]

    def step(
        self, dt_s: float, wheel_rate_cmd_rad_s: tuple[float, ...], steer_angle_cmd_rad: tuple[float, ...]
    ) -> PlantState:
        n = int(round(dt_s / self.physics_step_s))
        if n < 1 or abs(n * self.physics_step_s - dt_s) > 1e-9:
            raise SimInputError(
                f"dt_s={dt_s!r} is not a whole number of physics steps of {self.physics_step_s!r} s"
            )
        self._update_sand()
        pos, _ = self._base_pose_velocity()
        # the cable only needs the per-step spring when the rover is near the end of it
        self._cable_active = (
            self.umbilical.distance_m(pos[0], pos[1]) > self.umbilical.length_m - CABLE_WATCH_M
        )
        if not self._cable_active:
            self._tension = 0.0
        self._update_rate_trims(dt_s)
        r_before = self._rotation()
        v0 = self._last_velocity_site
        for _ in range(n):
            self._substep(wheel_rate_cmd_rad_s, steer_angle_cmd_rad)
        self._t += dt_s
        # mean body rate over the tick from the rotation it made: what a delta-gyro integrates
        mean_rate = _rotation_vector(_mat_t_mul(r_before, self._rotation()))
        self._state = self._read_state(dt_s, tuple(w / dt_s for w in mean_rate), v0)
        return self._state

    # -- internals -----------------------------------------------------------------------------------
    def _update_rate_trims(self, dt_s: float) -> None:
        """Once a tick: the drive rate loop's integral terms.

        pybullet's velocity motor acts like a stiff viscous coupling: under load the wheel lags its
        target (about 25 % on a 20 deg slope). A real rate loop has an integral term; here it acts
        on the common mode (one scale factor for every turning wheel), which restores the commanded
        rates without making six rigidly coupled wheels fight, plus a small per-wheel part bounded
        by WHEEL_TRIM_LIMIT_RAD_S (larger ones make the wheels fight in a turn in place).
        """
        joints = self._client.getJointStates(self._rover, self._drive_idx)
        rates = [d.rate_rad_s for d in self.actuators.drives]
        turning = [i for i, r in enumerate(rates) if abs(r) > 1e-4 and not self.actuators.drives[i].stalled]
        if not turning:
            self._rate_trim = 0.0
            self._wheel_trim = [0.0] * 6
            return
        wanted = sum(abs(rates[i]) for i in turning)
        got = sum(joints[i][1] / self._wheel_scale * math.copysign(1.0, rates[i]) for i in turning)
        self._rate_trim += RATE_TRIM_GAIN_PER_S * (wanted - got) / wanted * dt_s
        self._rate_trim = min(RATE_TRIM_MAX, max(-RATE_TRIM_MAX, self._rate_trim))
        bound = WHEEL_TRIM_LIMIT_RAD_S / RATE_TRIM_GAIN_PER_S
        for i in range(6):
            if i in turning:
                error = rates[i] * (1.0 + self._rate_trim) - joints[i][1] / self._wheel_scale
                self._wheel_trim[i] = min(bound, max(-bound, self._wheel_trim[i] + error * dt_s))
            else:
                self._wheel_trim[i] = 0.0

    def _substep(self, wheel_rate_cmd: tuple[float, ...], steer_cmd: tuple[float, ...]) -> None:
        c, dt = self._client, self.physics_step_s
        rates, angles = self.actuators.update(dt, wheel_rate_cmd, steer_cmd)
        positions, velocities, gains, forces = [], [], [], []
        # Brakes go on when no wheel is driven any more, all at once, so the small differences of the
        # six deceleration ramps are not locked into the suspension as stress (which makes a parked
        # rover creep). A wheel at zero while others still turn is held by its rate loop at zero.
        driven = [
            abs(rate) > 1e-4 and not d.stalled for rate, d in zip(rates, self.actuators.drives, strict=True)
        ]
        park = not any(driven)
        self._update_parking(park)
        if park and any(b is None for b in self._brake_angle):
            joints = c.getJointStates(self._rover, self._drive_idx)
            self._brake_angle = [
                js[0] if b is None else b for js, b in zip(joints, self._brake_angle, strict=True)
            ]
        scale = self._wheel_scale  # joint space: the nominal wheel turning as fast as the true one rolls
        for i, rate in enumerate(rates):
            stalled = self.actuators.drives[i].stalled
            if driven[i]:
                self._brake_angle[i] = None
                positions.append(0.0)
                velocities.append(scale * (rate * (1.0 + self._rate_trim)
                                           + RATE_TRIM_GAIN_PER_S * self._wheel_trim[i]))
                gains.append(0.0)
                forces.append(DRIVE_TORQUE_LIMIT_NM / scale)
            elif park or stalled:  # braked (a jammed wheel is locked): held at its angle
                if self._brake_angle[i] is None:
                    self._brake_angle[i] = c.getJointState(self._rover, self._drive_idx[i])[0]
                positions.append(self._brake_angle[i])
                velocities.append(0.0)
                gains.append(BRAKE_POSITION_GAIN)
                forces.append(STALL_TORQUE_NM if stalled else BRAKE_TORQUE_NM)
            else:
                self._brake_angle[i] = None
                positions.append(0.0)
                velocities.append(0.0)
                gains.append(0.0)
                forces.append(DRIVE_TORQUE_LIMIT_NM / scale)
        drive_targets = (positions, velocities, gains, forces)
        if drive_targets != self._last_drive_targets:  # pybullet keeps motor targets between steps
            c.setJointMotorControlArray(
                self._rover,
                self._drive_idx,
                pybullet.POSITION_CONTROL,
                targetPositions=positions,
                targetVelocities=velocities,
                forces=forces,
                positionGains=gains,
                velocityGains=[1.0] * 6,
            )
            self._last_drive_targets = drive_targets
        steer_forces = [
            STALL_TORQUE_NM if s.stalled else STEER_TORQUE_LIMIT_NM for s in self.actuators.steers
        ]
        steer_targets = (angles, steer_forces)
        if steer_targets != self._last_steer_targets:
            c.setJointMotorControlArray(
                self._rover,
                self._steer_idx,
                pybullet.POSITION_CONTROL,
                targetPositions=[a + o for a, o in zip(angles, self._steer_offset, strict=True)],
                forces=steer_forces,
                positionGains=[STEER_POSITION_GAIN] * 4,
            )
            self._last_steer_targets = steer_targets
        tension = 0.0
        if self._cable_active:
            pos, vel = self._base_pose_velocity()
            fx, fy, tension = self.umbilical.spring_force_n(pos[0], pos[1], vel[0], vel[1])
            self._tension = tension
        if tension > 0.0:
            com, _ = c.getBasePositionAndOrientation(self._rover)
            c.applyExternalForce(self._rover, -1, [fx, -fy, 0.0], com, pybullet.WORLD_FRAME)
        if any(self._in_sand):
            load = geometry.ROVER_MASS_KG * GRAVITY_M_S2 / 6.0
            states = c.getLinkStates(self._rover, self._drive_idx, computeLinkVelocity=1)
            for i, in_sand in enumerate(self._in_sand):
                if not in_sand:
                    continue
                lin = states[i][6]
                speed = math.hypot(lin[0], lin[1])
                if speed < 1e-5:
                    continue
                # compaction (load-proportional) plus soil flow (speed-proportional): with the low sand
                # friction the wheels cannot carry both at full speed, so they slide: steady slip
                t = self.terrain
                f = t.sand_rolling_resistance * load * min(1.0, speed / 0.005) + t.sand_viscous_n_s_m * speed
                c.applyExternalForce(
                    self._rover,
                    self._drive_idx[i],
                    [-f * lin[0] / speed, -f * lin[1] / speed, 0.0],
                    states[i][0],
                    pybullet.WORLD_FRAME,
                )
        c.stepSimulation()

    def _update_parking(self, park: bool) -> None:
        """Parking brake: with every wheel braked and the rover at rest, hold the chassis where it is.

        Braked wheels alone are not enough in Bullet: with the corners steered, the iterative solver
        builds self-balancing stress in the six held wheels until they slide, and a parked rover
        creeps (about 2 mm/s after a tight arc). A real braked rover does not, so while parked the
        chassis is pinned by a fixed constraint; the wheels may still steer. Released as soon as a
        wheel is driven.
        """
        c = self._client
        if not park or not self._parking_allowed:
            if self._park_constraint is not None:
                c.removeConstraint(self._park_constraint)
                self._park_constraint = None
            return
        if self._park_constraint is not None:
            return
        lin, _ = c.getBaseVelocity(self._rover)
        if math.sqrt(lin[0] ** 2 + lin[1] ** 2 + lin[2] ** 2) > PARK_SPEED_M_S:
            return
        com, orn = c.getBasePositionAndOrientation(self._rover)
        self._park_constraint = c.createConstraint(
            self._rover,
            -1,
            -1,
            -1,
            pybullet.JOINT_FIXED,
            [0, 0, 0],
            [0, 0, 0],
            com,
            childFrameOrientation=orn,
        )
        c.changeConstraint(self._park_constraint, maxForce=PARK_FORCE_N)

    def _rotation(self) -> list[list[float]]:
        """R_site_rnav of the chassis now."""
        _, orn = self._client.getBasePositionAndOrientation(self._rover)
        m = self._client.getMatrixFromQuaternion(orn)
        # R_site_rnav = C R_pb C with C = diag(1, -1, -1)
        return [[m[0], -m[1], -m[2]], [-m[3], m[4], m[5]], [-m[6], m[7], m[8]]]

    def _update_sand(self) -> None:
        """Once a tick: which wheels are in sand; those get the sand friction."""
        c = self._client
        states = c.getLinkStates(self._rover, self._drive_idx)
        for i, s in enumerate(states):
            in_sand = self.terrain.in_sand(s[0][0], -s[0][1])
            if in_sand != self._in_sand[i]:
                friction = WHEEL_FRICTION * (
                    self.terrain.sand_friction / self.terrain.ground_friction if in_sand else 1.0
                )
                c.changeDynamics(self._rover, self._drive_idx[i], lateralFriction=friction)
                self._in_sand[i] = in_sand

    def _base_pose_velocity(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """RNAV origin position and velocity in the site frame."""
        c = self._client
        com, orn = c.getBasePositionAndOrientation(self._rover)
        lin, ang = c.getBaseVelocity(self._rover)
        m = c.getMatrixFromQuaternion(orn)
        off = self._com_offset
        r_off = (
            m[0] * off[0] + m[1] * off[1] + m[2] * off[2],
            m[3] * off[0] + m[4] * off[1] + m[5] * off[2],
            m[6] * off[0] + m[7] * off[1] + m[8] * off[2],
        )
        origin = (com[0] - r_off[0], com[1] - r_off[1], com[2] - r_off[2])
        # velocity of the origin point: v_com + w x (origin - com)
        d = (-r_off[0], -r_off[1], -r_off[2])
        v = (
            lin[0] + ang[1] * d[2] - ang[2] * d[1],
            lin[1] + ang[2] * d[0] - ang[0] * d[2],
            lin[2] + ang[0] * d[1] - ang[1] * d[0],
        )
        return _to_site(origin), _to_site(v)

    def _attitude(self) -> tuple[float, float, float]:
        """(heading, pitch, roll) of RNAV in the site frame, ZYX Euler."""
        r = self._rotation()
        heading = math.atan2(r[1][0], r[0][0])
        pitch = -math.asin(max(-1.0, min(1.0, r[2][0])))
        roll = math.atan2(r[2][1], r[2][2])
        return heading, pitch, roll

    def _body_rate(self) -> tuple[float, float, float]:
        _, ang = self._client.getBaseVelocity(self._rover)
        heading, pitch, roll = self._attitude()
        return site_to_body(_to_site(ang), heading, pitch, roll)

    def _read_state(self, dt_s: float, mean_rate: tuple[float, float, float], v0) -> PlantState:
        c = self._client
        pos, vel = self._base_pose_velocity()
        heading, pitch, roll = self._attitude()
        accel_site = (
            tuple((a - b) / dt_s for a, b in zip(vel, v0, strict=True)) if dt_s > 0 else (0.0, 0.0, 0.0)
        )
        self._last_velocity_site = vel
        joints = c.getJointStates(self._rover, self._drive_idx)
        steer_joints = c.getJointStates(self._rover, self._steer_idx)
        links = c.getLinkStates(self._rover, self._drive_idx, computeLinkVelocity=1)
        r = geometry.WHEEL_RADIUS_M
        _, base_orn = c.getBasePositionAndOrientation(self._rover)
        bm = c.getMatrixFromQuaternion(base_orn)
        up = (bm[2], bm[5], bm[8])
        slips, contacts = [], []
        for i, (js, ls) in enumerate(zip(joints, links, strict=True)):
            m = c.getMatrixFromQuaternion(ls[5])
            axle = (m[1], m[4], m[7])  # wheel link y axis in the world (does not turn with the wheel)
            fwd = _cross(axle, up)  # rolling direction, in the chassis plane (so slopes count)
            norm = math.sqrt(fwd[0] ** 2 + fwd[1] ** 2 + fwd[2] ** 2) or 1.0
            ground = (ls[6][0] * fwd[0] + ls[6][1] * fwd[1] + ls[6][2] * fwd[2]) / norm
            slips.append(longitudinal_slip(r * js[1], ground, eps_m_s=2e-4))
            contacts.append(bool(c.getContactPoints(bodyA=self._rover, linkIndexA=self._drive_idx[i])))
        return PlantState(
            time_s=self._t,
            x_m=pos[0],
            y_m=pos[1],
            z_m=pos[2],
            heading_rad=heading,
            roll_rad=roll,
            pitch_rad=pitch,
            velocity_site_m_s=vel,
            body_rate_rad_s=self._body_rate(),
            mean_body_rate_rad_s=mean_rate,
            specific_force_m_s2=specific_force_body(accel_site, heading, pitch, roll),  # type: ignore[arg-type]
            wheel_angle_rad=tuple((js[0] - z) / self._wheel_scale
                                  for js, z in zip(joints, self._wheel_angle_zero, strict=True)),
            wheel_rate_rad_s=tuple(js[1] / self._wheel_scale for js in joints),
            wheel_torque_nm=tuple(js[3] * self._wheel_scale for js in joints),
            steer_angle_rad=tuple(s[0] - o for s, o in zip(steer_joints, self._steer_offset, strict=True)),
            steer_rate_rad_s=tuple(s[1] for s in steer_joints),
            wheel_slip=tuple(slips),
            wheel_contact=tuple(contacts),
            umbilical=self.umbilical.status(pos[0], pos[1], self._tension),
        )

    def bare_step_rate_hz(self, steps: int = 2000) -> float:
        """Physics steps per wall second of this model with no I/O and no Python per-step work."""
        import time

        c = self._client
        start = time.perf_counter()
        for _ in range(steps):
            c.stepSimulation()
        return steps / (time.perf_counter() - start)
