"""Scenario files: TOML → frozen, typed, validated config (DESIGN.md, "Scenario files").

Every section is a frozen dataclass whose fields carry their defaults, units (in the name) and allowed
range (field metadata). `load_scenario(path)` validates strictly: an unknown key names the file and the
closest valid key; a bad value names the key, the value and what is allowed. `to_toml(scenario)` writes
the resolved scenario (every default filled in) for the run folder.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import tomli_w

from sim.errors import ScenarioError
from sim.world.vtypes import VTYPES


def _range(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False) -> dict:
    """Field metadata: allowed closed range [lo, hi] ((lo, hi] with lo_open)."""
    return {"lo": lo, "hi": hi, "lo_open": lo_open}


def num(default: float | None, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False):
    return field(default=default, metadata=_range(lo, hi, lo_open=lo_open))


@dataclass(frozen=True)
class EnvironmentConfig:
    terrain: bool = True
    clutter: float = num(0.5, 0.0, 1.0)  # density of poles, barriers, signs, trees beside the road


@dataclass(frozen=True)
class RoadConfig:
    kind: Literal["straight", "arc", "s_curve", "net", "opendrive", "intersection"] = "straight"
    length_m: float = num(400.0, 10.0, 20000.0)
    lanes: int = num(3, 1, 8)
    lane_width_m: float = num(3.5, 2.0, 6.0)
    speed_limit_mps: float = num(27.8, 1.0, 70.0)
    bidirectional: bool = False
    grade_pct: float = num(0.0, -15.0, 15.0)
    radius_m: float = num(300.0, 20.0, 100000.0)  # arc, s_curve
    angle_deg: float = num(60.0, 1.0, 270.0)  # arc, s_curve (per bend)
    path: str = ""  # net/opendrive: relative to the scenario file, or "sumo:tools/..."
    reference_edge: str = ""  # net/opendrive: edge whose lanes define the road frame and the station
    reference_lane: int = num(0, 0, 16)  # lane index on the reference edge (0 = rightmost, SUMO's order)
    approach_m: float = num(150.0, 0.0, 5000.0)  # arc, s_curve: straight approach and exit; net: lead-in
    # cross-section and vertical curves (straight, arc, s_curve; DESIGN.md "Complex road segments")
    crossfall_pct: float = num(0.0, 0.0, 10.0)  # each carriageway falls to its outer edge (two-way: a crown)
    superelevation_pct: float = num(0.0, 0.0, 15.0)  # arc, s_curve: bends bank towards their inside
    runoff_m: float = num(60.0, 0.0, 1000.0)  # banking runs in/out linearly over this, centred on tangent points
    grade_end_pct: float = num(0.0, -15.0, 15.0)  # grade after the vertical curve
    vertical_curve_m: float = num(0.0, 0.0, 5000.0)  # parabolic crest/sag centred on the mount station; 0: none
    vertical_curve_offset_m: float = num(0.0, -5000.0, 5000.0)  # the curve's centre: this far past the station
    # intersection
    arms: int = num(4, 3, 4)  # arm 0 approaches from the west (the reference); 4: W S E N, 3: W S E (a tee)
    arm_length_m: float = num(150.0, 20.0, 5000.0)
    junction: Literal["priority", "traffic_light"] = "priority"
    environment: EnvironmentConfig = field(default_factory=EnvironmentConfig)


TURNS = ("straight", "left", "right")
DEFAULT_TURN_SHARES = {"straight": 0.6, "left": 0.2, "right": 0.2}


@dataclass(frozen=True)
class TrafficConfig:
    flow_veh_h: float = num(1800.0, 0.0, 20000.0)  # per direction
    vtype_mix: dict = field(default_factory=lambda: {"passenger": 0.8, "truck": 0.15, "motorcycle": 0.05})
    lane_change: Literal["none", "default", "aggressive"] = "default"
    routes: str = ""  # net/opendrive: SUMO routes file (also "sumo:..."); empty: flows on the reference edge
    depart_lane: Literal["best", "random", "free"] = "best"  # SUMO departLane of the generated flows
    warmup_s: float = num(-1.0, -1.0, 3600.0)  # [s] traffic before t = 0; -1: auto (road filled end to end)
    turn_shares: dict = field(default_factory=lambda: dict(DEFAULT_TURN_SHARES))  # intersection, every arm


@dataclass(frozen=True)
class SensorConfig:
    model: str = "ouster-os1-64"  # a name from the sensor catalogue (`roadcal sensors`)
    # unset (None): the model's native rate and its native column count at that rate (`roadcal sensors`)
    rate_hz: float | None = num(None, 0.0, 100.0, lo_open=True)
    columns: int | None = num(None, 1, 100000)
    range_noise_m: float = num(0.03, 0.0, 1.0)  # 1-sigma Gaussian range noise
    angle_jitter_deg: float = num(0.0, 0.0, 1.0)  # 1-sigma beam direction jitter
    dropout: float = num(0.0, 0.0, 1.0)  # probability that a return is lost
    rain_rate_mm_h: float = num(0.0, 0.0, 200.0)  # [mm/h] rain: returns lost with range, near returns (weather.py)
    motion_slice_s: float = num(0.0005, 0.0, 0.1)  # vehicle poses are re-evaluated every slice (0: per column)
    threads: int = num(2, 1, 64)  # ray-casting threads (embreex releases the GIL); frames under 131,072 rays use one


@dataclass(frozen=True)
class MountConfig:
    station_m: float = num(200.0, 0.0, 100000.0)  # along the reference lane
    offset_m: float = num(6.0, -200.0, 200.0)  # lateral from the reference lane centre, + right of travel
    height_m: float = num(6.0, 0.2, 100.0)  # above the road surface
    roll_deg: float = num(0.0, -45.0, 45.0, lo_open=True)  # mis-mount, road frame, Z-Y-X
    pitch_deg: float = num(0.0, -45.0, 45.0, lo_open=True)
    yaw_deg: float = num(0.0, -90.0, 90.0, lo_open=True)


EventKind = Literal["bump", "drop", "duplicate", "sector", "spurious", "nan", "stamp_jump", "restart"]


@dataclass(frozen=True)
class EventConfig:
    """A bump (the mount moves) or a fault (what the calibrator receives changes; sim/loop/faults.py).
    Only the keys of EVENT_KEYS[kind] may be set; duration_s = 0: the one frame starting at or after at_s."""

    at_s: float = num(0.0, 0.0)
    kind: EventKind = "bump"
    droll_deg: float = num(0.0, -45.0, 45.0)  # bump
    dpitch_deg: float = num(0.0, -45.0, 45.0)
    dyaw_deg: float = num(0.0, -90.0, 90.0)
    duration_s: float = num(0.0, 0.0, 86400.0)  # [s] how long a lasting fault lasts
    probability: float = num(1.0, 0.0, 1.0)  # drop: each frame in the window is lost with this probability
    from_deg: float = num(0.0, -360.0, 360.0)  # sector: no returns from this azimuth (sensor frame) ...
    to_deg: float = num(90.0, -360.0, 360.0)  # ... counter-clockwise to this one
    fraction: float = num(0.05, 0.0, 1.0)  # spurious: share of returns replaced by near ones; nan: made NaN
    offset_s: float = num(1.0, 0.0, 86400.0, lo_open=True)  # stamp_jump: later stamps shift by this


EVENT_KEYS: dict[str, tuple[str, ...]] = {  # the keys each kind takes besides at_s and kind
    "bump": ("droll_deg", "dpitch_deg", "dyaw_deg"),
    "drop": ("duration_s", "probability"),
    "duplicate": ("duration_s",),
    "sector": ("duration_s", "from_deg", "to_deg"),
    "spurious": ("duration_s", "fraction"),
    "nan": ("duration_s", "fraction"),
    "stamp_jump": ("offset_s",),
    "restart": (),
}


def _check_event_keys(table: dict, ev: EventConfig, file: str, prefix: str) -> None:
    """A key that does not apply to the event's kind is an error, not silently ignored."""
    allowed = ("at_s", "kind", *EVENT_KEYS[ev.kind])
    for key in table:
        if key not in allowed:
            raise ScenarioError(f"{file}: {prefix}{key} does not apply to kind = '{ev.kind}'; "
                                f"its keys: {', '.join(allowed)}")
    if ev.kind == "sector" and (ev.to_deg - ev.from_deg) % 360.0 == 0.0:
        raise _bad(file, f"{prefix}to_deg", ev.to_deg, "an azimuth other than from_deg (mod 360)")


@dataclass(frozen=True)
class CalibratorConfig:
    name: str = "centreline"
    # the loop records a frame whose update raises and goes on; this many in a row stop the run (exit 1)
    max_consecutive_failures: int = num(10, 1, 1000000)
    # where the calibrator works: its own process (sim.loop.calibproc; started once per process of the
    # loop's, then reused), or a thread of the loop's process, where it and the scan hold each other up on
    # the GIL (the loop 1.3-1.7x slower: issue 10)
    runs_in: Literal["thread", "process"] = "process"
    params: dict = field(default_factory=dict)  # the calibrator's own keys, checked by the calibrator


@dataclass(frozen=True)
class OutputConfig:
    dir: str = "runs/{name}"
    rrd: bool = True
    export_frames: bool = False
    rrd_every_n_frames: int = num(1, 1, 10000)  # decimation of logged scans for long runs
    rrd_max_mb: float = num(0.0, 0.0, 1e6)  # [MB] size budget of recording.rrd: fewer scans, every scalar; 0: none


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    seed: int = num(42, 0, 2**31 - 1)
    duration_s: float = num(120.0, 0.0, 86400.0, lo_open=True)
    step_s: float = num(0.1, 0.001, 1.0)
    road: RoadConfig = field(default_factory=RoadConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    mount: MountConfig = field(default_factory=MountConfig)
    events: tuple[EventConfig, ...] = ()
    calibrator: CalibratorConfig = field(default_factory=CalibratorConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    source: str = field(default="", compare=False)  # the file it was read from (not written back)


_FREE_TABLES = {("calibrator",)}  # sections whose unknown keys are passed on (to the calibrator)


def _num(v: float) -> str:
    """A bound as written: whole numbers in full (2147483647, not 2.14748e+09)."""
    return str(int(v)) if float(v).is_integer() and abs(v) < 1e15 else f"{v:g}"


def _allowed(meta: dict) -> str:
    lo, hi = meta.get("lo"), meta.get("hi")
    left = "(" if meta.get("lo_open") else "["
    if lo is not None and hi is not None:
        return f"{left}{_num(lo)}, {_num(hi)}]"
    if lo is not None:
        return f"{'>' if meta.get('lo_open') else '>='} {_num(lo)}"
    return f"<= {_num(hi)}"


def _bad(where: str, key: str, value: Any, allowed: str) -> ScenarioError:
    return ScenarioError(f"{where}: {key} = {value!r} is not allowed; expected {allowed}")


def _check_value(where: str, key: str, value: Any, ftype: Any, meta: dict) -> Any:
    """Type- and range-check one scalar; returns the value converted to the field's type."""
    origin = typing.get_origin(ftype)
    if origin is Literal:
        choices = typing.get_args(ftype)
        if value not in choices:
            raise _bad(where, key, value, "one of " + " | ".join(choices))
        return value
    if ftype is bool:
        if not isinstance(value, bool):
            raise _bad(where, key, value, "true or false")
        return value
    if ftype is str:
        if not isinstance(value, str):
            raise _bad(where, key, value, "a string")
        return value
    if ftype in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            kind = "an integer" if ftype is int else "a number"
            raise _bad(where, key, value, f"{kind} {_allowed(meta)}" if meta else kind)
        if ftype is int and not float(value).is_integer():
            raise _bad(where, key, value, f"an integer {_allowed(meta)}")
        if not math.isfinite(value):
            raise _bad(where, key, value, f"a finite number {_allowed(meta)}")
        lo, hi = meta.get("lo"), meta.get("hi")
        if (lo is not None and (value < lo or (meta.get("lo_open") and value == lo))) or (
            hi is not None and value > hi
        ):
            raise _bad(where, key, value, _allowed(meta))
        return ftype(value)
    if ftype is dict:
        if not isinstance(value, dict):
            raise _bad(where, key, value, "a table")
        return dict(value)
    raise AssertionError(f"unhandled field type {ftype!r}")


def _build(cls: type, table: dict, file: str, prefix: str) -> Any:
    """Validate `table` against dataclass `cls`; `prefix` is the dotted TOML path of the table."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "source"}
    kwargs: dict[str, Any] = {}
    extra: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        if key not in fields or key == "params":
            if tuple(prefix.rstrip(".").split(".")) in _FREE_TABLES:
                extra[key] = value
                continue
            close = difflib.get_close_matches(key, list(fields), n=1)
            hint = f"; did you mean '{prefix}{close[0]}'?" if close else f"; valid keys: {', '.join(fields)}"
            raise ScenarioError(f"{file}: unknown key '{dotted}'{hint}")
        ftype = hints[key]
        if typing.get_origin(ftype) is types.UnionType:  # `float | None`: unset means a derived default
            ftype = next(t for t in typing.get_args(ftype) if t is not type(None))
        if dataclasses.is_dataclass(ftype):
            if not isinstance(value, dict):
                raise _bad(file, dotted, value, "a table")
            kwargs[key] = _build(ftype, value, file, dotted + ".")
        elif typing.get_origin(ftype) is tuple:  # [[events]]
            item_cls = typing.get_args(ftype)[0]
            if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
                raise _bad(file, dotted, value, "an array of tables ([[events]])")
            kwargs[key] = tuple(_build(item_cls, v, file, f"{dotted}[{i}].") for i, v in enumerate(value))
            for i, (v, ev) in enumerate(zip(value, kwargs[key], strict=True)):
                _check_event_keys(v, ev, file, f"{dotted}[{i}].")
        else:
            kwargs[key] = _check_value(file, dotted, value, ftype, dict(fields[key].metadata))
    if extra:
        kwargs["params"] = extra
    missing = [f.name for f in fields.values() if f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING and f.name not in kwargs]
    if missing:
        raise ScenarioError(f"{file}: missing required key '{prefix}{missing[0]}'")
    return cls(**kwargs)


NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")  # a plain file name: never a path, never . or ..
NAME_ALLOWED = "a plain file name (letters, digits, _ . -; not starting with . or -)"


def check_name(value: str, where: str) -> str:
    """`value` if it is a plain file name (scenario names, catalogue names), else a one-line ScenarioError."""
    if not (isinstance(value, str) and NAME_PATTERN.fullmatch(value)):
        raise ScenarioError(f"{where} = {value!r} is not allowed; expected {NAME_ALLOWED}")
    return value


def _check_output_dir(s: Scenario, file: str) -> None:
    """output.dir may use {name} only; with a plain name the run folder stays inside the folder it names."""
    try:
        s.output.dir.format(name=s.name)
    except (KeyError, IndexError, ValueError):
        raise _bad(file, "output.dir", s.output.dir, "a folder, optionally with {name} in it") from None


def _check_cross(s: Scenario, file: str) -> None:
    """Checks that involve more than one key."""
    check_name(s.name, f"{file}: name")
    _check_output_dir(s, file)
    mix = s.traffic.vtype_mix
    for vtype, share in mix.items():
        if vtype not in VTYPES:
            close = difflib.get_close_matches(vtype, VTYPES, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise ScenarioError(
                f"{file}: traffic.vtype_mix.{vtype} is not a vehicle type; allowed: {', '.join(VTYPES)}{hint}")
        if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 <= share <= 1:
            raise _bad(file, f"traffic.vtype_mix.{vtype}", share, "a share in [0, 1]")
    if mix and sum(mix.values()) <= 0:
        raise _bad(file, "traffic.vtype_mix", mix, "shares that sum to more than 0")
    _check_turn_shares(s, file)
    _check_road_shape(s, file)
    if s.road.kind in ("net", "opendrive"):
        if not s.road.path:
            raise ScenarioError(f"{file}: road.path is required when road.kind = '{s.road.kind}'")
        if not s.road.reference_edge:
            raise ScenarioError(f"{file}: road.reference_edge is required when road.kind = '{s.road.kind}'")


def _check_turn_shares(s: Scenario, file: str) -> None:
    shares = s.traffic.turn_shares
    for turn, share in shares.items():
        if turn not in TURNS:
            close = difflib.get_close_matches(turn, TURNS, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise ScenarioError(f"{file}: traffic.turn_shares.{turn} is not a turn; allowed: {', '.join(TURNS)}{hint}")
        if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 <= share <= 1:
            raise _bad(file, f"traffic.turn_shares.{turn}", share, "a share in [0, 1]")
    if sum(shares.values()) <= 0:
        raise _bad(file, "traffic.turn_shares", shares, "shares that sum to more than 0")
    if s.road.kind != "intersection" and shares != DEFAULT_TURN_SHARES:
        raise ScenarioError(f"{file}: traffic.turn_shares applies to road.kind = 'intersection' only "
                            f"(road.kind = '{s.road.kind}')")
    if s.road.kind == "intersection" and s.road.arms == 3 and shares.get("straight", 0) + shares.get("right", 0) <= 0:
        raise _bad(file, "traffic.turn_shares", shares, "a share > 0 for straight or right: arm 0 of a 3-arm "
                   "junction (a tee, stem to the south) has no left turn")


# keys of the built cross-section and profile, with the road kinds they mean something on
_SHAPE_KEYS = {"crossfall_pct": ("straight", "arc", "s_curve"), "superelevation_pct": ("arc", "s_curve"),
               "grade_end_pct": ("straight", "arc", "s_curve"), "vertical_curve_m": ("straight", "arc", "s_curve"),
               "vertical_curve_offset_m": ("straight", "arc", "s_curve"), "grade_pct": ("straight", "arc", "s_curve")}


def _check_road_shape(s: Scenario, file: str) -> None:
    """A cross-section or profile key is an error where it would be ignored: on kinds that do not build
    it (net, opendrive, intersection: their geometry is the net's; superelevation on a straight: no bend),
    and a grade change without a vertical curve (a kink is no road)."""
    road = s.road
    for key, kinds in _SHAPE_KEYS.items():
        value = getattr(road, key)
        if value != 0 and road.kind not in kinds:
            raise _bad(file, f"road.{key}", value, f"0 on road.kind = '{road.kind}' (it applies to "
                       f"{' | '.join(kinds)})")
    defaults = RoadConfig()
    for key in ("arms", "arm_length_m", "junction"):
        if road.kind != "intersection" and getattr(road, key) != getattr(defaults, key):
            raise ScenarioError(f"{file}: road.{key} applies to road.kind = 'intersection' only "
                                f"(road.kind = '{road.kind}')")
    if road.vertical_curve_m == 0 and road.grade_end_pct != 0:
        raise _bad(file, "road.grade_end_pct", road.grade_end_pct,
                   "0 unless road.vertical_curve_m > 0 (the grade changes over a vertical curve)")
    if road.vertical_curve_m == 0 and road.vertical_curve_offset_m != 0:
        raise _bad(file, "road.vertical_curve_offset_m", road.vertical_curve_offset_m,
                   "0 unless road.vertical_curve_m > 0")


def parse_scenario(data: dict, file: str = "<scenario>") -> Scenario:
    """Validate a parsed TOML document (dict) into a Scenario."""
    scenario = _build(Scenario, data, file, "")
    _check_cross(scenario, file)
    return dataclasses.replace(scenario, source=file)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file. Raises ScenarioError with a one-line message."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"scenario file not found: {path}") from None
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario file {path}: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    return parse_scenario(data, str(path))


def with_overrides(s: Scenario, **changes: Any) -> Scenario:
    """A copy with dotted-key overrides, validated like the file: with_overrides(s, **{"mount.yaw_deg": 3})."""
    data = to_dict(s)
    for dotted, value in changes.items():
        *parents, leaf = dotted.split(".")
        table = data
        for p in parents:
            table = table.setdefault(p, {})
        table[leaf] = value
    return parse_scenario(data, s.source or "<overrides>")


def resolve_path(s: Scenario, value: str) -> Path:
    """A file named in the scenario: "sumo:..." is under SUMO_HOME, else relative to the scenario file."""
    if value.startswith("sumo:"):
        import sumo  # the eclipse-sumo wheel

        return Path(sumo.SUMO_HOME) / value[len("sumo:"):]
    p = Path(value)
    if not p.is_absolute() and s.source and not s.source.startswith("<"):
        p = Path(s.source).parent / p
    return p


def with_absolute_paths(s: Scenario) -> Scenario:
    """A copy whose file references (road.path, traffic.routes, sensor.model = "file:...") are absolute, so
    the copy written to a run folder re-runs from there ("sumo:..." paths are left as they are)."""
    changes: dict[str, Any] = {}
    for key, value in (("road.path", s.road.path), ("traffic.routes", s.traffic.routes)):
        if value and not value.startswith("sumo:"):
            changes[key] = str(resolve_path(s, value).resolve())
    if s.sensor.model.startswith("file:"):
        changes["sensor.model"] = "file:" + str(resolve_path(s, s.sensor.model[len("file:"):]).resolve())
    return with_overrides(s, **changes) if changes else s


# ---- writing the resolved scenario -------------------------------------------------------------------

def to_dict(obj: Any) -> Any:
    """Dataclass tree → plain dicts/lists (calibrator params flattened into the calibrator table)."""
    if dataclasses.is_dataclass(obj):
        out: dict[str, Any] = {}
        for f in dataclasses.fields(obj):
            if f.name == "source" or (isinstance(obj, EventConfig) and f.name not in ("at_s", "kind")
                                       and f.name not in EVENT_KEYS[obj.kind]):
                continue
            value = getattr(obj, f.name)
            if value is None:  # unset, derived later (sensor.columns): TOML has no null, the key is left out
                continue
            if isinstance(obj, CalibratorConfig) and f.name == "params":
                out.update(value)
            else:
                out[f.name] = to_dict(value)
        return out
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def to_toml(s: Scenario) -> str:
    """The resolved scenario as TOML text; parse_scenario(tomllib.loads(to_toml(s))) == s.

    tomli-w escapes what a hand writer misses: newlines and control characters in strings, keys that are
    not bare words (a calibrator parameter "my key")."""
    return "# resolved scenario: every default filled in\n" + tomli_w.dumps(to_dict(s), multiline_strings=False)
