"""Dispersions as data: a TOML file of distributions, and each run's draw from (seed, run index).

A file has sections of fields; each field is a number (a constant) or one table naming its law:

    [plant]
    slip = { uniform = [0.0, 0.2] }                               # low, high
    wheel_radius_error = { normal = 0.0, sigma = 0.004, bounds = [-0.012, 0.012] }  # truncated
    [terrain]
    kind = { choice = ["flat", "slope", "sand"], weights = [2, 1, 1] }
    seed = { integer = [0, 999999] }                              # inclusive

Every field is optional (absent: its nominal value, `FIELDS`). A bad file raises DispersionError
naming the file and the field. `draw(seed, index)` is a pure function of (file, seed, index): each
field has its own numpy stream, `SeedSequence(seed, spawn_key=(index, field number))`, so one run
can be drawn alone, in any order, on any host, and adding a run never changes another's draw.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from firmware_model.geometry import STEERED
from procedures.errors import ProcedureError
from procedures.tomlfile import read_toml
from vstb_sim.terrain import MAX_SLOPE_DEG, TERRAIN_NAMES

DEFAULT_DISPERSIONS = Path(__file__).resolve().parent.parent / "dispersions" / "marsyard.toml"
MAX_TRUNCATION_TRIES = 10_000
"""Rejection draws allowed for a truncated normal before the file is called unusable."""


class DispersionError(ProcedureError, ValueError):
    """A dispersions file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class FieldSpec:
    """One dispersed quantity: its nominal value, how many values a draw takes, the domain it must stay
    in (open or closed ends), and whether it is a terrain name or an integer."""

    nominal: Any
    count: int = 1
    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False
    kind: str = "float"  # float, int, terrain
    help: str = ""


FIELDS: dict[tuple[str, str], FieldSpec] = {
    ("terrain", "kind"): FieldSpec("flat", kind="terrain", help="flat, slope, rocks, sand, marsyard"),
    ("terrain", "slope_deg"): FieldSpec(10.0, low=0.0, high=MAX_SLOPE_DEG, low_open=True,
                                        help="slope angle (deg) when kind = slope"),
    ("terrain", "seed"): FieldSpec(0, low=0, high=2**31 - 1, kind="int", help="the terrain's seed"),
    ("plant", "slip"): FieldSpec(0.0, low=0.0, high=0.95, help="slip everywhere (fraction, kinematic)"),
    ("plant", "sand_slip"): FieldSpec(0.0, low=0.0, high=0.95, help="extra slip in sand (kinematic)"),
    ("plant", "wheel_radius_error"): FieldSpec(0.0, low=-0.2, high=0.2,
                                               help="true wheel radius / nominal - 1 (fraction)"),
    ("plant", "steer_offset_rad"): FieldSpec(0.0, count=len(STEERED), low=-0.2, high=0.2,
                                             help="each corner's true angle minus its encoder's (rad)"),
    ("imu", "gyro_bias_rad_s"): FieldSpec(0.0, count=3, low=-0.01, high=0.01, help="per axis (rad/s)"),
    ("imu", "gyro_noise_rad_s"): FieldSpec(2e-4, low=0.0, high=0.01, help="1-sigma per sample (rad/s)"),
    ("start", "heading_rad"): FieldSpec(0.0, low=-math.pi, high=math.pi, help="start heading, site frame"),
    ("goal", "jitter_m"): FieldSpec(0.0, count=2, low=-0.5, high=0.5,
                                    help="added to the goal, rover frame x and y (m)"),
    ("umbilical", "length_m"): FieldSpec(30.0, low=5.0, high=100.0, low_open=False, help="cable (m)"),
}
FIELD_NUMBER = {key: number for number, key in enumerate(FIELDS)}
"""Each field's stream number (its spawn key): the table's order, never reused."""


@dataclass(frozen=True)
class Law:
    """One field's distribution: constant, uniform, normal (truncated to bounds), integer or choice."""

    name: str
    params: dict[str, Any]

    def sample(self, rng: np.random.Generator, count: int) -> list[Any]:
        p = self.params
        if self.name == "constant":
            return [p["value"]] * count
        if self.name == "uniform":
            return [float(v) for v in rng.uniform(p["low"], p["high"], size=count)]
        if self.name == "integer":
            return [int(v) for v in rng.integers(p["low"], p["high"], size=count, endpoint=True)]
        if self.name == "choice":
            picks = rng.choice(len(p["values"]), size=count, p=p["weights"])
            return [p["values"][int(i)] for i in picks]
        out: list[Any] = []
        for _ in range(count):  # normal, truncated to its bounds by rejection
            for _ in range(MAX_TRUNCATION_TRIES):
                value = float(rng.normal(p["mean"], p["sigma"]))
                if p["low"] <= value <= p["high"]:
                    out.append(value)
                    break
        return out

    def mean(self) -> float:
        """The law's mean (numeric laws)."""
        return _moments(self)[0]

    def std(self) -> float:
        """The law's standard deviation (numeric laws)."""
        return _moments(self)[1]


def _moments(law: Law) -> tuple[float, float]:
    p = law.params
    if law.name == "constant":
        return float(p["value"]), 0.0
    if law.name == "uniform":
        return (p["low"] + p["high"]) / 2.0, (p["high"] - p["low"]) / math.sqrt(12.0)
    if law.name == "integer":
        n = p["high"] - p["low"] + 1
        return (p["low"] + p["high"]) / 2.0, math.sqrt((n * n - 1) / 12.0)
    if law.name == "normal":  # truncated normal: the textbook moments
        mu, sigma = p["mean"], p["sigma"]
        if sigma == 0.0:
            return mu, 0.0
        a, b = (p["low"] - mu) / sigma, (p["high"] - mu) / sigma
        pdf = lambda z: math.exp(-0.5 * z * z) / math.sqrt(2 * math.pi) if math.isfinite(z) else 0.0  # noqa: E731
        cdf = lambda z: 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))  # noqa: E731
        mass = cdf(b) - cdf(a)
        za = a * pdf(a) if math.isfinite(a) else 0.0
        zb = b * pdf(b) if math.isfinite(b) else 0.0
        mean = mu + sigma * (pdf(a) - pdf(b)) / mass
        var = sigma**2 * (1.0 + (za - zb) / mass - ((pdf(a) - pdf(b)) / mass) ** 2)
        return mean, math.sqrt(max(var, 0.0))
    raise DispersionError(f"law {law.name} has no numeric moments")


@dataclass(frozen=True)
class Draw:
    """One run's dispersed parameters (SI units; the plant ones the flight software never sees)."""

    seed: int
    run_index: int
    terrain_kind: str
    slope_deg: float
    terrain_seed: int
    slip: float
    sand_slip: float
    wheel_radius_error: float
    steer_offset_rad: tuple[float, ...]
    gyro_bias_rad_s: tuple[float, float, float]
    gyro_noise_rad_s: float
    start_heading_rad: float
    goal_jitter_m: tuple[float, float]
    umbilical_length_m: float

    @property
    def terrain(self) -> str:
        """The emulator's terrain spec: the kind, with the exact angle for a slope."""
        return f"slope:{self.slope_deg!r}" if self.terrain_kind == "slope" else self.terrain_kind

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["terrain"] = self.terrain
        for key, value in out.items():
            if isinstance(value, tuple):
                out[key] = list(value)
        return out


@dataclass(frozen=True)
class Dispersions:
    """A loaded, checked dispersions file."""

    path: Path
    name: str
    description: str
    laws: dict[tuple[str, str], Law]

    def law(self, section: str, field_name: str) -> Law:
        """The field's law (a constant at its nominal value when the file leaves it out)."""
        key = (section, field_name)
        if key in self.laws:
            return self.laws[key]
        return Law("constant", {"value": FIELDS[key].nominal})

    def sample_field(self, seed: int, index: int, section: str, field_name: str) -> list[Any]:
        """The field's values for run `index` of a job seeded `seed` (its own stream)."""
        key = (section, field_name)
        stream = np.random.SeedSequence(seed, spawn_key=(index, FIELD_NUMBER[key]))
        values = self.law(section, field_name).sample(np.random.default_rng(stream), FIELDS[key].count)
        if len(values) != FIELDS[key].count:
            raise DispersionError(
                f"{self.path}: field {section}.{field_name}: no value within its bounds after "
                f"{MAX_TRUNCATION_TRIES} draws"
            )
        return values

    def draw(self, seed: int, index: int) -> Draw:
        """Run `index`'s draw: a pure function of (this file, seed, index)."""
        if seed < 0 or index < 0:
            raise DispersionError(f"seed and run index must be >= 0, got seed {seed}, index {index}")

        def one(section: str, field_name: str) -> Any:
            return self.sample_field(seed, index, section, field_name)[0]

        def many(section: str, field_name: str) -> tuple[Any, ...]:
            return tuple(self.sample_field(seed, index, section, field_name))

        return Draw(
            seed=seed,
            run_index=index,
            terrain_kind=one("terrain", "kind"),
            slope_deg=float(one("terrain", "slope_deg")),
            terrain_seed=int(one("terrain", "seed")),
            slip=float(one("plant", "slip")),
            sand_slip=float(one("plant", "sand_slip")),
            wheel_radius_error=float(one("plant", "wheel_radius_error")),
            steer_offset_rad=tuple(float(v) for v in many("plant", "steer_offset_rad")),
            gyro_bias_rad_s=tuple(float(v) for v in many("imu", "gyro_bias_rad_s")),  # type: ignore[arg-type]
            gyro_noise_rad_s=float(one("imu", "gyro_noise_rad_s")),
            start_heading_rad=float(one("start", "heading_rad")),
            goal_jitter_m=tuple(float(v) for v in many("goal", "jitter_m")),  # type: ignore[arg-type]
            umbilical_length_m=float(one("umbilical", "length_m")),
        )


# ---- loading --------------------------------------------------------------------------------------


def _number(value: Any, where: str, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise DispersionError(f"{where}: {what} must be a finite number, got {value!r}")
    return float(value)


def _pair(value: Any, where: str, what: str) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise DispersionError(f"{where}: {what} must be [low, high], got {value!r}")
    low, high = (_number(v, where, what) for v in value)
    if not low <= high:
        raise DispersionError(f"{where}: {what} must have low <= high, got {value!r}")
    return low, high


def _inside(spec: FieldSpec, low: float, high: float, where: str) -> None:
    """Refuse a law whose values can leave the field's domain."""
    low_bad = low < spec.low or (spec.low_open and low <= spec.low)
    high_bad = high > spec.high or (spec.high_open and high >= spec.high)
    if low_bad or high_bad:
        lo_bracket = "(" if spec.low_open else "["
        hi_bracket = ")" if spec.high_open else "]"
        raise DispersionError(
            f"{where}: values from {low:g} to {high:g} leave the field's domain "
            f"{lo_bracket}{spec.low:g}, {spec.high:g}{hi_bracket} ({spec.help})"
        )


def parse_law(raw: Any, spec: FieldSpec, where: str) -> Law:
    """One field's law from its TOML value; DispersionError names `where` (file and field)."""
    if spec.kind == "terrain":
        if isinstance(raw, str):
            raw = {"constant": raw}
        if not isinstance(raw, dict) or set(raw) - {"choice", "weights", "constant"}:
            raise DispersionError(
                f"{where}: expected a terrain name or {{ choice = [names], weights = [w] }}, got {raw!r}"
            )
        values = [raw["constant"]] if "constant" in raw else raw.get("choice")
        if not isinstance(values, list) or not values:
            raise DispersionError(f"{where}: choice must be a non-empty list of terrain names")
        for name in values:
            if name not in TERRAIN_NAMES:
                raise DispersionError(
                    f"{where}: unknown terrain {name!r}: choose among {', '.join(TERRAIN_NAMES)}"
                )
        if "constant" in raw:
            return Law("constant", {"value": raw["constant"]})
        weights_raw = raw.get("weights", [1.0] * len(values))
        if not isinstance(weights_raw, list) or len(weights_raw) != len(values):
            raise DispersionError(f"{where}: weights must be a list as long as choice ({len(values)})")
        weights = [_number(w, where, "each weight") for w in weights_raw]
        total = sum(weights)
        if any(w < 0 for w in weights) or not 0 < total < math.inf:  # a sum beyond floats made them all 0
            raise DispersionError(
                f"{where}: weights must be >= 0 with a positive, finite sum, got {weights_raw!r}"
            )
        return Law("choice", {"values": values, "weights": [w / total for w in weights]})
    if isinstance(raw, int | float) and not isinstance(raw, bool):
        value = _number(raw, where, "a constant")
        if spec.kind == "int" and value != int(value):  # as integer laws' bounds: never truncated
            raise DispersionError(f"{where}: an integer field's constant must be a whole number, got {raw!r}")
        _inside(spec, value, value, where)
        return Law("constant", {"value": int(value) if spec.kind == "int" else value})
    if not isinstance(raw, dict) or len({"uniform", "normal", "integer", "constant"} & set(raw)) != 1:
        raise DispersionError(
            f"{where}: expected a number or one of {{ uniform = [low, high] }}, "
            f"{{ normal = MEAN, sigma = S, bounds = [low, high] }}, {{ integer = [low, high] }}, got {raw!r}"
        )
    if "constant" in raw:
        return parse_law(raw["constant"], spec, where)
    if "integer" in raw:
        _unknown_keys(raw, {"integer"}, where)
        low, high = _pair(raw["integer"], where, "integer")
        if low != int(low) or high != int(high):
            raise DispersionError(f"{where}: integer bounds must be whole numbers, got {raw['integer']!r}")
        _inside(spec, low, high, where)
        return Law("integer", {"low": int(low), "high": int(high)})
    if spec.kind == "int":
        raise DispersionError(f"{where}: an integer field takes a number or {{ integer = [low, high] }}")
    if "uniform" in raw:
        _unknown_keys(raw, {"uniform"}, where)
        low, high = _pair(raw["uniform"], where, "uniform")
        _inside(spec, low, high, where)
        return Law("uniform", {"low": low, "high": high})
    _unknown_keys(raw, {"normal", "sigma", "bounds"}, where)
    mean = _number(raw["normal"], where, "normal (the mean)")
    sigma = _number(raw.get("sigma"), where, "sigma")
    if sigma < 0:
        raise DispersionError(f"{where}: sigma must be >= 0, got {sigma!r}")
    if "bounds" not in raw:
        raise DispersionError(f"{where}: a normal law needs bounds = [low, high] (it is truncated to them)")
    low, high = _pair(raw["bounds"], where, "bounds")
    if not low <= mean <= high:
        raise DispersionError(f"{where}: the mean {mean:g} must lie within bounds [{low:g}, {high:g}]")
    _inside(spec, low, high, where)
    return Law("normal", {"mean": mean, "sigma": sigma, "low": low, "high": high})


def _unknown_keys(raw: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise DispersionError(
            f"{where}: unknown key {', '.join(unknown)} (allowed: {', '.join(sorted(allowed))})"
        )


def parse_dispersions(data: dict[str, Any], path: Path) -> Dispersions:
    """Check a dispersions table already read from TOML; DispersionError names the file and field."""
    sections = {section for section, _ in FIELDS}
    header = data.get("dispersions", {})
    if not isinstance(header, dict):
        raise DispersionError(f"{path}: [dispersions] must be a table of name and description")
    _unknown_keys(header, {"name", "description"}, f"{path}: [dispersions]")
    laws: dict[tuple[str, str], Law] = {}
    for section, table in data.items():
        if section == "dispersions":
            continue
        if section not in sections:
            raise DispersionError(
                f"{path}: unknown section [{section}] (sections: {', '.join(sorted(sections))})"
            )
        if not isinstance(table, dict):
            raise DispersionError(f"{path}: [{section}] must be a table of fields")
        for field_name, raw in table.items():
            key = (section, field_name)
            where = f"{path}: field {section}.{field_name}"
            if key not in FIELDS:
                known = ", ".join(f for s, f in FIELDS if s == section)
                raise DispersionError(f"{where}: unknown field (fields of [{section}]: {known})")
            laws[key] = parse_law(raw, FIELDS[key], where)
    return Dispersions(
        path=path,
        name=str(header.get("name", path.stem)),
        description=str(header.get("description", "")),
        laws=laws,
    )


def load_dispersions(path: str | Path = DEFAULT_DISPERSIONS) -> Dispersions:
    """Read and check a TOML dispersions file; DispersionError names the file and the field."""
    path = Path(path)
    data = read_toml(path, "dispersions file", DispersionError)
    return parse_dispersions(data, path)
