"""The scenario file: an operator's mission as data (``scenarios/scn-*.yaml``), validated with
pydantic. Coordinates are WGS-84 degrees and metres; the loader converts them once to local NED
about ``origin`` (the protected site, hold point or area centre of the task family).

Sections: ``briefing.methane`` (the METHANE report), ``task`` (which family evaluates it and
its own parameters), ``blue_force`` and ``red_force`` (composition, spawn as a lat/lon/alt list
or a formation generator, rules of engagement, red behaviour), ``environment`` (wind, GPS
denial and spoofing, EW jamming, comms dropout, NOTAM ceiling, geofence, no-fly and civilian
zones), ``safety`` (the safety shield: on unless switched off, its separation, margins and
fallback), ``success_criteria`` (a human sentence beside a machine-checkable predicate),
``rewards`` (registry term -> weight), ``episode``, ``audit``, ``council`` and ``metadata``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
from pathlib import Path
from typing import Any, Literal

import pydantic

from ..yamlio import read_yaml, validate

Strict = pydantic.ConfigDict(extra="forbid")

FAMILIES = ("hover", "waypoint", "formation", "search", "patrol", "escort", "intercept", "payload", "contest")
# Airframe names in compositions ("4x_Strix_interceptor" -> strix): the airframes shipped in
# sim/airframes, and what operators call the hostile classes we model with them.
AIRFRAME_ALIASES = {"strix": "strix", "crazyflie": "crazyflie", "dji_mavic": "strix", "hostile_uas": "strix", "ir": "strix"}
# Red behaviours and the families that model them (docs/scenarios.md describes each).
BEHAVIOURS = {
    "script_waypoint": "intercept",
    "evasive": "intercept",
    "swarm_rush": "intercept",
    "interceptor": "payload",
    "ground_threat": "escort",
    "self_play": "contest",
}


class GeoPoint(pydantic.BaseModel):
    model_config = Strict
    lat: float = pydantic.Field(ge=-90.0, le=90.0, description="degrees north")
    lon: float = pydantic.Field(ge=-180.0, le=180.0, description="degrees east")
    alt_m: float = pydantic.Field(0.0, ge=-500.0, le=10_000.0, description="m above the origin's ground")


class GeoCircle(pydantic.BaseModel):
    model_config = Strict
    lat: float = pydantic.Field(ge=-90.0, le=90.0)
    lon: float = pydantic.Field(ge=-180.0, le=180.0)
    radius_m: float = pydantic.Field(gt=0.0, le=50_000.0)
    name: str = ""


class Methane(pydantic.BaseModel):
    model_config = Strict
    major_incident: bool
    exact_location: str
    type: str
    hazards: list[str]
    access: str
    numbers: str
    execution: str


class Briefing(pydantic.BaseModel):
    model_config = Strict
    methane: Methane


class FormationSpawn(pydantic.BaseModel):
    """A generated spawn: ``count`` drones in a line, wedge, grid or ring about ``centre``."""

    model_config = Strict
    formation: Literal["line", "wedge", "grid", "ring"]
    centre: GeoPoint
    spacing_m: float = pydantic.Field(10.0, gt=0.0, le=1000.0)
    heading_deg: float = pydantic.Field(0.0, ge=-360.0, le=360.0)


GROUND_KINDS = ("rpg_team", "ied")  # ground threats of the escort family (they do not fly)


def parse_composition(text: str) -> list[tuple[int, str]]:
    """``"4x_Strix_interceptor"`` -> [(4, "strix")]; ``"2x_rpg_team+1x_ied"`` -> [(2, "rpg_team"),
    (1, "ied")]. Each part is a count, ``x_``, and an airframe (or ground threat) name."""
    out = []
    for part in text.split("+"):
        match = re.fullmatch(r"(\d+)x_([A-Za-z0-9]+(?:_[A-Za-z0-9]+)*)", part.strip())
        if not match:
            raise ValueError(f"composition {text!r} must look like '4x_Strix_interceptor' (count, 'x_', airframe), parts joined by '+'")
        count, name = int(match.group(1)), match.group(2).lower()
        kind = next((k for k in GROUND_KINDS if name == k), None) or next(
            (a for alias, a in AIRFRAME_ALIASES.items() if name == alias or name.startswith(alias + "_")), None
        )
        if kind is None:
            raise ValueError(f"unknown airframe {name!r} in composition {text!r}; known: {sorted(AIRFRAME_ALIASES) + list(GROUND_KINDS)}")
        out.append((count, kind))
    return out


def _count_and_airframe(text: str) -> tuple[int, str]:
    """Drones and their airframe (one airframe per force); ground threats count as no drones."""
    parts = parse_composition(text)
    flying = [(c, k) for c, k in parts if k not in GROUND_KINDS]
    if len({k for _, k in flying}) > 1:
        raise ValueError(f"composition {text!r} mixes airframes; use one airframe per force")
    return sum(c for c, _ in flying), (flying[0][1] if flying else "strix")


class Force(pydantic.BaseModel):
    model_config = Strict
    composition: str
    spawn: list[GeoPoint] | FormationSpawn | None = None

    @property
    def count(self) -> int:
        return _count_and_airframe(self.composition)[0]

    @property
    def airframe(self) -> str:
        return _count_and_airframe(self.composition)[1]

    @pydantic.model_validator(mode="after")
    def _check(self) -> "Force":
        count, _ = _count_and_airframe(self.composition)
        if count > 64:
            raise ValueError(f"a force has 0 to 64 drones (composition says {count})")
        if isinstance(self.spawn, list) and len(self.spawn) != count:
            raise ValueError(f"spawn lists {len(self.spawn)} points for a composition of {count}")
        return self


class BlueForce(Force):
    rules_of_engagement: Literal["intercept_only_no_kinetic", "identify_before_capture", "observe_only"] = "intercept_only_no_kinetic"


class RedForce(Force):
    behavior: Literal["script_waypoint", "evasive", "swarm_rush", "interceptor", "ground_threat", "self_play"]
    params: dict[str, float] = {}
    payload_weight_g: float = pydantic.Field(0.0, ge=0.0, le=50_000.0)


class Wind(pydantic.BaseModel):
    model_config = Strict
    speed_ms: float = pydantic.Field(0.0, ge=0.0, le=30.0, description="largest mean wind, m/s")
    gust_ms: float = pydantic.Field(0.0, ge=0.0, le=15.0, description="gust standard deviation, m/s")


class Environment(pydantic.BaseModel):
    model_config = Strict
    wind: Wind = Wind()
    gps_denied: bool = False
    gps_spoofing: bool = False
    ew_jamming: bool = False
    comms_dropout: float = pydantic.Field(0.0, ge=0.0, le=1.0, description="probability a report is lost per tick")
    notam_ceiling_m: float | None = pydantic.Field(None, gt=0.0, le=10_000.0)
    geofence: list[GeoPoint] = pydantic.Field([], description="polygon vertices in order (3 to 16)")
    no_fly_zones: list[GeoCircle] = pydantic.Field([], max_length=8)
    civilian_zones: list[GeoCircle] = pydantic.Field([], max_length=8)

    @pydantic.field_validator("geofence")
    @classmethod
    def _polygon(cls, v: list[GeoPoint]) -> list[GeoPoint]:
        if v and not 3 <= len(v) <= 16:
            raise ValueError(f"a geofence has 3 to 16 vertices (got {len(v)})")
        return v


class Safety(pydantic.BaseModel):
    """The safety shield (docs/safety.md). On by default in a scenario: an operator's mission
    flies with the filter between the policy and the vehicle unless the file says otherwise."""

    model_config = Strict
    enabled: bool = True
    min_separation_m: float = pydantic.Field(4.0, gt=0.0, le=500.0, description="m between any two blue drones")
    margin_m: float = pydantic.Field(1.5, ge=0.0, le=500.0, description="m kept clear of every boundary beyond the braking distance")
    max_decel_ms2: float = pydantic.Field(4.0, gt=0.0, le=30.0, description="m/s^2 the braking curve assumes")
    response_s: float = pydantic.Field(0.6, ge=0.0, le=10.0, description="s before braking bites (tick plus velocity-loop lag)")
    velocity_feedback: float = pydantic.Field(1.0, ge=0.0, le=10.0, description="times the excess of the actual closing speed over the curve that the command is pulled below it")
    civilian_keep_out: bool = True
    fallback: Literal["hover", "best_effort"] = "hover"


class Criterion(pydantic.BaseModel):
    """``metric comparator value`` over one episode's results (docs/scenarios.md lists metrics)."""

    model_config = Strict
    text: str
    metric: str = pydantic.Field(pattern=r"^(success|hard_stops|crashes|episode_seconds|return|total\.[a-z0-9_]+|final\.[a-z0-9_]+)$")
    comparator: Literal[">=", "<=", ">", "<", "=="]
    value: float


class Task(pydantic.BaseModel):
    model_config = Strict
    family: Literal["hover", "waypoint", "formation", "search", "patrol", "escort", "intercept", "payload", "contest"]
    bvr: bool = False  # contest only: the beyond-visual-range variant (identification before capture)
    params: dict[str, float | list[float]] = {}  # the family's own parameters (EnvParams.task)


class Episode(pydantic.BaseModel):
    model_config = Strict
    duration_s: float = pydantic.Field(60.0, gt=0.0, le=3600.0)


class Audit(pydantic.BaseModel):
    model_config = Strict
    emit_per_episode: int = pydantic.Field(1, ge=1, le=100_000, description="episodes per audit record")


class Council(pydantic.BaseModel):
    model_config = Strict
    review: Literal["required", "optional", "none"] = "none"


class Metadata(pydantic.BaseModel):
    model_config = Strict
    classification: Literal["OFFICIAL", "OFFICIAL-SENSITIVE", "UNCLASSIFIED"] = "OFFICIAL"
    operator_review: Literal["pending", "approved", "rejected"] = "pending"
    notes: str = ""


class Scenario(pydantic.BaseModel):
    model_config = Strict
    id: str = pydantic.Field(pattern=r"^scn-\d{3}$")
    name: str
    version: str | float | int
    origin: GeoPoint
    briefing: Briefing
    task: Task
    blue_force: BlueForce
    red_force: RedForce | None = None
    environment: Environment = Environment()
    safety: Safety = Safety()
    success_criteria: list[Criterion] = pydantic.Field(min_length=1)
    rewards: dict[str, float | None] = {}
    episode: Episode = Episode()
    audit: Audit = Audit()
    council: Council = Council()
    metadata: Metadata = Metadata()

    @pydantic.field_validator("red_force")
    @classmethod
    def _behaviour(cls, red: RedForce | None, info: pydantic.ValidationInfo) -> RedForce | None:
        # Here rather than in _consistent so the error names red_force (and its line), not the
        # top level. task is validated first (field order); when it failed, _consistent is moot.
        task = info.data.get("task")
        if red is not None and task is not None:
            wanted = BEHAVIOURS[red.behavior]
            if wanted != task.family:
                raise ValueError(f"red behaviour {red.behavior!r} is modelled by the {wanted} family, not {task.family}")
        return red

    @pydantic.model_validator(mode="after")
    def _consistent(self) -> "Scenario":
        family = self.task.family
        if family in ("intercept", "payload", "contest") and (self.red_force is None or self.red_force.count == 0):
            raise ValueError(f"the {family} family needs a red_force of drones")
        if self.blue_force.count == 0:
            raise ValueError("blue_force has no drones")
        return self


def as_dict(scenario: Scenario) -> dict[str, Any]:
    return scenario.model_dump(mode="json")


@dataclasses.dataclass(frozen=True)
class LoadedScenario:
    scenario: Scenario
    path: Path
    lines: dict
    digest: str  # sha256 of the file's bytes (audit records cite it)


def load_scenario(path: str | Path) -> LoadedScenario:
    """Read and validate a scenario file (no JAX: curriculum loading and the council use it)."""
    path = Path(path)
    data, lines = read_yaml(path)
    scenario = validate(Scenario, data, file=path, lines=lines)
    return LoadedScenario(scenario, path, lines, hashlib.sha256(path.read_bytes()).hexdigest())
