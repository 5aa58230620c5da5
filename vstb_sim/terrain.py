"""Seeded, reproducible terrains for both plants.

A terrain is data: a ground surface (a plane, optionally tilted, plus seeded undulations), embedded
rocks (spheres partly buried) and sand patches (discs of low friction and high rolling resistance).
The physics plant turns it into collision shapes; the kinematic plant samples `elevation_m` under the
wheels for z, roll and pitch. Same name and seed, same terrain.

Names: flat, slope[:DEG] (uphill toward site +x, 0 < DEG <= 20, default 15), rocks, sand,
marsyard (the default: gentle undulations, small rocks, a sand patch). `Terrain.rotated(angle)` turns a
terrain about the site origin: a rover starting there at heading 0 then faces the terrain as it would
at heading -angle on the unturned one (Monte Carlo's start heading, without moving the onboard estimate).
"""

from __future__ import annotations

import dataclasses
import math
import random
from dataclasses import dataclass

from vstb_sim.errors import SimInputError

TERRAIN_NAMES: tuple[str, ...] = ("flat", "slope", "rocks", "sand", "marsyard")
DEFAULT_TERRAIN = "marsyard"
MAX_SLOPE_DEG = 20.0
HAZARD_PROTRUSION_M = 0.3
"""A rock sticking out at least this far (m) is a hazard the hazcams report; the rest are driven over."""


@dataclass(frozen=True)
class Rock:
    """A rock in the site frame: centre (x, y), sphere radius and how far it sticks out of the ground (m)."""

    x_m: float
    y_m: float
    radius_m: float
    protrusion_m: float


@dataclass(frozen=True)
class SandPatch:
    """A disc of sand (site frame, m)."""

    x_m: float
    y_m: float
    radius_m: float


@dataclass(frozen=True)
class Undulation:
    """One sinusoid of the ground elevation: amplitude (m), wave vector (rad/m), phase (rad)."""

    amplitude_m: float
    kx_rad_m: float
    ky_rad_m: float
    phase_rad: float


@dataclass(frozen=True)
class Terrain:
    """Ground elevation is positive up (m); the site frame's z is down, so z = -elevation."""

    name: str
    seed: int
    slope_rad: float = 0.0
    """Uphill toward `slope_azimuth_rad`."""
    undulations: tuple[Undulation, ...] = ()
    rocks: tuple[Rock, ...] = ()
    sand: tuple[SandPatch, ...] = ()
    ground_friction: float = 0.8
    sand_friction: float = 0.35
    sand_rolling_resistance: float = 0.12
    """Compaction resistance in sand as a fraction of the wheel load."""
    sand_viscous_n_s_m: float = 10000.0
    """Soil-flow resistance per wheel in sand (N per m/s of wheel ground speed), physics plant only:
    with the sand friction it caps the ground speed, so wheels turning faster slip (about 20 % at
    4.2 cm/s)."""
    extent_m: float = 60.0
    """Side of the square area the terrain covers, centred on the site origin (m)."""
    slope_azimuth_rad: float = 0.0
    """The slope's uphill direction in the site frame (rad from +x toward +y; 0: site +x)."""

    def ground_elevation_m(self, x_m: float, y_m: float) -> float:
        """Elevation of the bare ground (no rocks), m up."""
        a = self.slope_azimuth_rad
        h = (x_m if a == 0.0 else x_m * math.cos(a) + y_m * math.sin(a)) * math.tan(self.slope_rad)
        for u in self.undulations:
            h += u.amplitude_m * math.sin(u.kx_rad_m * x_m + u.ky_rad_m * y_m + u.phase_rad)
        return h

    def elevation_m(self, x_m: float, y_m: float) -> float:
        """Elevation of the surface a wheel would rest on, including rock tops (m up)."""
        h = self.ground_elevation_m(x_m, y_m)
        for rock in self.rocks:
            d2 = (x_m - rock.x_m) ** 2 + (y_m - rock.y_m) ** 2
            if d2 < rock.radius_m**2:
                centre = self.ground_elevation_m(rock.x_m, rock.y_m) + rock.protrusion_m - rock.radius_m
                h = max(h, centre + math.sqrt(rock.radius_m**2 - d2))
        return h

    def in_sand(self, x_m: float, y_m: float) -> bool:
        return any((x_m - s.x_m) ** 2 + (y_m - s.y_m) ** 2 <= s.radius_m**2 for s in self.sand)

    def hazard_rocks(self) -> tuple[Rock, ...]:
        """Rocks tall enough for the hazcams to report."""
        return tuple(r for r in self.rocks if r.protrusion_m >= HAZARD_PROTRUSION_M)

    def rotated(self, angle_rad: float) -> Terrain:
        """This terrain turned by `angle_rad` about the site origin (from +x toward +y): the slope's
        uphill direction, the undulations' wave vectors, the rocks and the sand patches. The elevation
        at the turned point is the elevation at the point before (to rounding). 0 returns it unchanged."""
        if not math.isfinite(angle_rad):
            raise SimInputError(f"terrain rotation must be a finite angle (rad), got {angle_rad!r}")
        if angle_rad == 0.0:
            return self
        c, s = math.cos(angle_rad), math.sin(angle_rad)
        undulations = tuple(
            dataclasses.replace(u, kx_rad_m=c * u.kx_rad_m - s * u.ky_rad_m,
                                ky_rad_m=s * u.kx_rad_m + c * u.ky_rad_m)
            for u in self.undulations
        )
        rocks = tuple(dataclasses.replace(r, x_m=c * r.x_m - s * r.y_m, y_m=s * r.x_m + c * r.y_m)
                      for r in self.rocks)
        sand = tuple(dataclasses.replace(p, x_m=c * p.x_m - s * p.y_m, y_m=s * p.x_m + c * p.y_m)
                     for p in self.sand)
        return dataclasses.replace(self, slope_azimuth_rad=self.slope_azimuth_rad + angle_rad,
                                   undulations=undulations, rocks=rocks, sand=sand)


def fit_stance(
    terrain: Terrain, x_m: float, y_m: float, heading_rad: float, wheels: tuple[tuple[float, float], ...]
) -> tuple[float, float, float]:
    """(elevation of the RNAV origin (m up), roll, pitch (rad)) of a plane fitted under the wheels.

    `wheels` are the wheel positions in RNAV (x forward, y right). Ground rising ahead is nose up
    (pitch > 0); ground rising to the right puts the left side down (roll < 0).
    """
    ch, sh = math.cos(heading_rad), math.sin(heading_rad)
    rows, heights = [], []
    for wx, wy in wheels:
        rows.append((1.0, wx, wy))
        heights.append(terrain.elevation_m(x_m + wx * ch - wy * sh, y_m + wx * sh + wy * ch))
    h0, dh_dx, dh_dy = _least_squares_plane(rows, heights)
    return h0, math.atan(-dh_dy), math.atan(dh_dx)


def _least_squares_plane(
    rows: list[tuple[float, float, float]], values: list[float]
) -> tuple[float, float, float]:
    """Solve the 3-parameter least squares by its normal equations (Cramer's rule)."""
    ata = [[sum(r[i] * r[j] for r in rows) for j in range(3)] for i in range(3)]
    atb = [sum(r[i] * v for r, v in zip(rows, values, strict=True)) for i in range(3)]

    def det(m: list[list[float]]) -> float:
        return (
            m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
        )

    d = det(ata)
    out = []
    for k in range(3):
        mk = [[atb[i] if j == k else ata[i][j] for j in range(3)] for i in range(3)]
        out.append(det(mk) / d)
    return out[0], out[1], out[2]


def _random_rocks(
    rng: random.Random, count: int, radius_range_m: tuple[float, float], half_extent_m: float, clear_m: float
) -> list[Rock]:
    """Rocks placed uniformly, none within `clear_m` of the site origin (where the rover starts)."""
    rocks: list[Rock] = []
    while len(rocks) < count:
        x = rng.uniform(-half_extent_m, half_extent_m)
        y = rng.uniform(-half_extent_m, half_extent_m)
        radius = rng.uniform(*radius_range_m)
        if math.hypot(x, y) < clear_m + radius:
            continue
        rocks.append(Rock(x, y, radius, protrusion_m=radius * rng.uniform(0.4, 0.8)))
    return rocks


def make_terrain(spec: str, seed: int = 0) -> Terrain:
    """Build a terrain from its name (see the module docstring). ValueError names a bad spec."""
    name, _, arg = spec.strip().partition(":")
    name = name.lower()
    if name not in TERRAIN_NAMES:
        raise SimInputError(
            f"unknown terrain {spec!r}: choose one of {', '.join(TERRAIN_NAMES)} (slope may be slope:DEG)"
        )
    if arg and name != "slope":
        raise SimInputError(f"terrain {name!r} takes no argument, got {spec!r}")
    rng = random.Random(f"vstb-terrain-{name}-{seed}")
    if name == "flat":
        return Terrain(name, seed)
    if name == "slope":
        try:
            deg = float(arg) if arg else 15.0
        except ValueError:
            raise SimInputError(f"slope angle must be a number of degrees, got {arg!r} in {spec!r}") from None
        if not (0.0 < deg <= MAX_SLOPE_DEG):
            raise SimInputError(f"slope angle must be in (0, {MAX_SLOPE_DEG:g}] deg, got {deg:g}")
        return Terrain(name, seed, slope_rad=math.radians(deg))
    if name == "rocks":
        rocks = _random_rocks(rng, 80, (0.05, 0.2), 25.0, clear_m=3.0)
        for _ in range(4):  # a few hazards, well clear of the start
            angle = rng.uniform(-math.pi, math.pi)
            dist = rng.uniform(8.0, 20.0)
            rocks.append(Rock(dist * math.cos(angle), dist * math.sin(angle), 0.4, 0.35))
        return Terrain(name, seed, rocks=tuple(rocks))
    if name == "sand":
        patches = [SandPatch(4.0, 0.0, 3.0)]  # one straight ahead of the start, so slip is always met
        for _ in range(6):
            patches.append(SandPatch(rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(1.0, 4.0)))
        return Terrain(name, seed, sand=tuple(patches))
    undulations = tuple(
        Undulation(
            amplitude_m=rng.uniform(0.02, 0.05),
            kx_rad_m=2 * math.pi / rng.uniform(6.0, 15.0) * math.cos(a),
            ky_rad_m=2 * math.pi / rng.uniform(6.0, 15.0) * math.sin(a),
            phase_rad=rng.uniform(-math.pi, math.pi),
        )
        for a in (rng.uniform(-math.pi, math.pi) for _ in range(3))
    )
    rocks = tuple(_random_rocks(rng, 30, (0.04, 0.12), 25.0, clear_m=3.0))
    sand = (SandPatch(rng.uniform(-15, 15), rng.uniform(-15, 15), rng.uniform(2.0, 4.0)),)
    return Terrain(name, seed, undulations=undulations, rocks=rocks, sand=sand)
