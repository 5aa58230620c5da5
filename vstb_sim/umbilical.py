"""The umbilical cable: an anchor held by the test buddies and a fixed usable length.

paid_out is the straight anchor-to-rover distance. The cable is too heavy for the rover to drag
(paper section 6), so at the limit it holds the rover back: the kinematic plant removes the outward
part of the motion, the physics plant feels a stiff spring toward the anchor. Tension is what the
cable carries: zero while slack, the spring force (physics) or the traction the wheels push with
(kinematic) while taut.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_model.interface import UmbilicalStatus
from vstb_sim.errors import SimInputError
from wire.codec import limits

MAX_CABLE_LENGTH_M = limits("UMBILICAL_STATUS", "LENGTH")[1]
"""The longest cable UMBILICAL_STATUS.LENGTH can carry (m)."""
DEFAULT_CABLE_LENGTH_M = 30.0


@dataclass
class Umbilical:
    """Anchor position (site frame, m) and cable length (m)."""

    anchor_x_m: float = 0.0
    anchor_y_m: float = 0.0
    length_m: float = DEFAULT_CABLE_LENGTH_M
    stiffness_n_m: float = 200000.0
    """Spring rate of the taut cable in the physics plant (N/m): the full traction of the rover
    (about 7 kN) stretches it 3.5 cm, so the rover cannot drag it."""
    damping_n_s_m: float = 20000.0
    pretension_n: float = 20.0
    """Tension of a cable that has just come taut (its weight on the buddies' hands), N."""
    taut_band_m: float = 0.005
    """Within this distance of the full length the cable counts as taut (m)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.length_m) and 0.0 < self.length_m <= MAX_CABLE_LENGTH_M):
            raise SimInputError(f"umbilical length must be in (0, {MAX_CABLE_LENGTH_M:g}] m (the "
                                f"UMBILICAL_STATUS.LENGTH range), got {self.length_m!r}")
        for name in ("anchor_x_m", "anchor_y_m"):
            if not math.isfinite(getattr(self, name)):
                raise SimInputError(f"umbilical {name} must be finite, got {getattr(self, name)!r}")

    def move_anchor(self, x_m: float, y_m: float) -> None:
        """The test buddies carry the anchor to (x, y) in the site frame."""
        if not (math.isfinite(x_m) and math.isfinite(y_m)):
            raise SimInputError(f"anchor position must be finite, got ({x_m!r}, {y_m!r})")
        self.anchor_x_m, self.anchor_y_m = float(x_m), float(y_m)

    def distance_m(self, x_m: float, y_m: float) -> float:
        return math.hypot(x_m - self.anchor_x_m, y_m - self.anchor_y_m)

    def is_taut(self, x_m: float, y_m: float) -> bool:
        return self.distance_m(x_m, y_m) >= self.length_m - self.taut_band_m

    def constrain(self, x_m: float, y_m: float) -> tuple[float, float, bool]:
        """Kinematic limit: pull a position beyond the cable length back onto the circle.

        Returns (x, y, blocked) where blocked says the cable stopped outward motion.
        """
        d = self.distance_m(x_m, y_m)
        if d <= self.length_m:
            return x_m, y_m, False
        scale = self.length_m / d
        return (
            self.anchor_x_m + (x_m - self.anchor_x_m) * scale,
            self.anchor_y_m + (y_m - self.anchor_y_m) * scale,
            True,
        )

    def spring_force_n(
        self, x_m: float, y_m: float, vx_m_s: float, vy_m_s: float
    ) -> tuple[float, float, float]:
        """Physics: horizontal force on the rover (fx, fy in N, site frame) and its magnitude (N)."""
        dx, dy = x_m - self.anchor_x_m, y_m - self.anchor_y_m
        d = math.hypot(dx, dy)
        stretch = d - self.length_m
        if stretch <= 0.0 or d < 1e-9:
            return 0.0, 0.0, 0.0
        ux, uy = dx / d, dy / d
        radial_speed = vx_m_s * ux + vy_m_s * uy
        tension = (
            self.pretension_n + self.stiffness_n_m * stretch + self.damping_n_s_m * max(0.0, radial_speed)
        )
        return -tension * ux, -tension * uy, tension

    def status(self, x_m: float, y_m: float, tension_n: float) -> UmbilicalStatus:
        """What the UMBILICAL node reports, given the tension the plant computed."""
        taut = self.is_taut(x_m, y_m)
        if taut:
            tension_n = max(tension_n, self.pretension_n)
        return UmbilicalStatus(
            paid_out_m=self.distance_m(x_m, y_m),
            length_m=self.length_m,
            tension_n=tension_n if taut else 0.0,
            taut=taut,
        )
