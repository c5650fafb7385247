"""Run configuration: defaults, scenario TOML files and CLI overrides, all validated."""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from bus_config.wire.keys import MAX_SEGMENTS
from tip_leader.trajectories import WaypointError, read_text_limited, resolve_trajectory, validate_waypoints

MAX_TICKS = 100_000_000
MAX_SCENARIO_BYTES = 1024 * 1024
_RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")  # a run directory's name, never a path


class ConfigError(ValueError):
    """Bad input: the message names the field and the reason, on one line."""


@dataclass
class RunConfig:
    """Everything a run needs; units cm, s, rad."""

    name: str = "default"
    description: str = ""
    segments: int = 5
    segment_length: float = 1.0
    init_bend: float = 0.3
    gain: float = 0.764
    gamma: float = 0.01
    dt: float = 0.01
    duration: float = 40.0
    target: list[float] | None = field(default_factory=lambda: [-1.5, 3.5, 0.0])
    trajectory: str | None = None
    spacing: float = 1.0
    integrator: str = "euler"
    controller: str = "consensus"
    # distributed run
    mode: str = "lockstep"
    rate: float = 100.0
    time_scale: float = 1.0
    faults: list[str] = field(default_factory=list)
    repair: str = "none"

    @property
    def ticks(self) -> int:
        return round(self.duration / self.dt)

    @property
    def initial_length(self) -> float:
        return self.segments * self.segment_length

    def waypoints(self, base_dir: Path | None = None) -> np.ndarray:
        """The leader's waypoint list: the point target, or the trajectory's points."""
        if self.trajectory is not None:
            ref = self.trajectory
            if base_dir is not None and ref not in ("asu",) and not Path(ref).is_absolute():
                candidate = base_dir / ref
                ref = str(candidate) if candidate.exists() else ref
            try:
                return resolve_trajectory(ref, self.initial_length, self.spacing)
            except WaypointError as exc:
                raise ConfigError(str(exc)) from None
        assert self.target is not None
        try:
            return validate_waypoints(np.array([self.target], dtype=float), "target")
        except WaypointError as exc:  # e.g. a coordinate beyond the bound
            raise ConfigError(str(exc)) from None

    def to_dict(self) -> dict:
        return asdict(self)


_CHOICES = {
    "integrator": ("euler", "rk4"),
    "controller": ("consensus", "centralized"),
    "mode": ("lockstep", "realtime"),
    "repair": ("none", "bridge"),
}


def _brief(value: object) -> str:
    """``value`` for an error message: at most 40 characters (a 400-digit integer stays one short line)."""
    text = str(value)
    return text if len(text) <= 40 else f"{text[:37]}..."


def _finite(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name}: expected a number, got {type(value).__name__}")
    try:
        x = float(value)
    except OverflowError:  # an integer too large for a float
        x = math.inf
    if not math.isfinite(x):
        raise ConfigError(f"{name}: must be a finite number, got {_brief(value)}")
    return x


def _positive(name: str, value: object, upper: float | None = None) -> float:
    x = _finite(name, value)
    if x <= 0:
        raise ConfigError(f"{name}: must be > 0, got {_brief(value)}")
    if upper is not None and x > upper:
        raise ConfigError(f"{name}: must be <= {upper:g}, got {_brief(value)}")
    return x


#: the stability bound of ``x' = -a x`` stepped at dt: ``a dt`` must stay below it (real-axis stability limit)
STABLE_STEP = {"euler": 2.0, "rk4": 2.785}
MAX_RATE = 100_000.0  # Hz, the step of an in-process realtime scenario included
MAX_TIME_SCALE = 1.0e4
MAX_DT = 10.0  # s


def path_laplacian_lambda_max(n: int) -> float:
    """The largest eigenvalue of the n-node path Laplacian, ``2 + 2 cos(pi / n)`` (0 for one segment)."""
    return 2.0 + 2.0 * math.cos(math.pi / n)


def _check_stable(cfg: RunConfig) -> None:
    """The discrete law must decay: the tip error (rate K, eq. 24) and the consensus (rates up to
    ``lambda_max`` of the Laplacian, eq. 33) each need ``rate x dt`` below the integrator's bound."""
    limit = STABLE_STEP.get(cfg.integrator)
    if limit is None:
        return  # an unknown integrator is named by the choices check
    fastest, what = max((cfg.gain, "gain K"), (path_laplacian_lambda_max(cfg.segments), "lambda_max of the consensus"))
    if fastest * cfg.dt >= limit:
        fix = "raise rate, lower time_scale or the gain" if cfg.mode == "realtime" else "lower dt or the gain"
        raise ConfigError(f"dt: {what} = {fastest:g} 1/s times dt = {cfg.dt:g} s is {fastest * cfg.dt:g}, not below "
                          f"{limit:g} ({cfg.integrator}): the discrete law would diverge; {fix}")


def validate(cfg: RunConfig) -> RunConfig:
    """Check every field; raise ConfigError naming the first bad one."""
    if isinstance(cfg.segments, bool) or not isinstance(cfg.segments, int):
        raise ConfigError(f"segments: expected an integer, got {cfg.segments!r}")
    if not 1 <= cfg.segments <= MAX_SEGMENTS:
        raise ConfigError(f"segments: must be between 1 and {MAX_SEGMENTS}, got {cfg.segments}")
    cfg.segment_length = _positive("segment_length", cfg.segment_length, 1.0e4)
    cfg.init_bend = _finite("init_bend", cfg.init_bend)
    if abs(cfg.init_bend) >= 2 * math.pi:
        raise ConfigError(f"init_bend: must lie in (-2 pi, 2 pi), got {cfg.init_bend}")
    cfg.gain = _positive("gain", cfg.gain, 1.0e3)
    cfg.gamma = _positive("gamma", cfg.gamma)
    cfg.dt = _positive("dt", cfg.dt, MAX_DT)
    cfg.duration = _positive("duration", cfg.duration)
    cfg.spacing = _positive("spacing", cfg.spacing)
    cfg.rate = _positive("rate", cfg.rate, MAX_RATE)
    cfg.time_scale = _positive("time_scale", cfg.time_scale, MAX_TIME_SCALE)
    if cfg.mode == "realtime" and cfg.integrator != "euler":
        raise ConfigError("integrator: realtime mode integrates with euler (zero-order hold)")
    _check_stable(cfg)
    steps = cfg.duration / cfg.dt
    if not math.isfinite(steps) or steps > MAX_TICKS + 1:  # guard before cfg.ticks rounds to int
        raise ConfigError(f"duration: {cfg.duration:g} s at dt={cfg.dt:g} s exceeds the limit of {MAX_TICKS} steps")
    if cfg.ticks < 1:
        raise ConfigError(f"duration: shorter than one step dt={cfg.dt}")
    if cfg.ticks > MAX_TICKS:
        raise ConfigError(f"duration: {cfg.ticks} steps exceeds the limit of {MAX_TICKS}")
    for key, choices in _CHOICES.items():
        value = getattr(cfg, key)
        if value not in choices:
            raise ConfigError(f"{key}: must be one of {', '.join(choices)}, got {_brief(repr(value))}")
    if cfg.trajectory is None and cfg.target is None:
        raise ConfigError("target: give a target point or a trajectory")
    if cfg.target is not None:
        if not isinstance(cfg.target, (list, tuple)) or len(cfg.target) not in (2, 3):
            raise ConfigError("target: expected 2 or 3 coordinates")
        cfg.target = [_finite("target", c) for c in cfg.target] + ([0.0] if len(cfg.target) == 2 else [])
    if cfg.trajectory is not None and not isinstance(cfg.trajectory, str):
        raise ConfigError("trajectory: expected a name or a file path")
    if not isinstance(cfg.name, str) or not isinstance(cfg.description, str):
        raise ConfigError("name: expected a string")
    if not _RUN_NAME.fullmatch(cfg.name):
        raise ConfigError(
            f"name: {cfg.name[:40]!r} is not a run name (1-64 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit; it names the run's directory)"
        )
    if not isinstance(cfg.faults, list) or not all(isinstance(f, str) for f in cfg.faults):
        raise ConfigError("faults: expected a list of fault specs")
    return cfg


_TYPES = {f.name: f.type for f in fields(RunConfig)}


def load_scenario(path: str | Path) -> tuple[dict, Path]:
    """Read a scenario TOML file into a dict of RunConfig keys; unknown keys are errors."""
    path = Path(path)
    try:
        text = read_text_limited(path, MAX_SCENARIO_BYTES)
    except ValueError as exc:  # missing, a directory, a FIFO or device, too large, not UTF-8
        raise ConfigError(f"scenario {path}: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"scenario {path}: not valid TOML ({exc})") from None
    except RecursionError:
        raise ConfigError(f"scenario {path}: not valid TOML (nested too deeply)") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        raise ConfigError(f"scenario {path}: not valid TOML ({exc})") from None
    faults = data.pop("faults", None)
    if faults is not None:
        if not isinstance(faults, list):
            raise ConfigError(f"scenario {path}: faults: expected [[faults]] tables or a list of specs")
        specs = []
        for item in faults:
            if isinstance(item, dict):
                if set(item) != {"spec"} or not isinstance(item["spec"], str):
                    raise ConfigError(f"scenario {path}: faults: each [[faults]] table holds one string 'spec'")
                specs.append(item["spec"])
            elif isinstance(item, str):
                specs.append(item)
            else:
                raise ConfigError(f"scenario {path}: faults: expected strings")
        data["faults"] = specs
    for key, value in data.items():
        if key not in _TYPES:
            raise ConfigError(f"scenario {path}: unknown key {key!r}")
        _check_type(f"scenario {path}: {key}", key, value)
    if "target" in data and "trajectory" in data:
        raise ConfigError(f"scenario {path}: target and trajectory: give one, not both")
    return data, path.parent


def _check_type(label: str, key: str, value: object) -> None:
    kind = _TYPES[key]
    ok = {
        "int": isinstance(value, int) and not isinstance(value, bool),
        "float": isinstance(value, (int, float)) and not isinstance(value, bool),
        "str": isinstance(value, str),
    }
    if kind in ok and not ok[kind]:
        raise ConfigError(f"{label}: expected {kind}, got {type(value).__name__}")
    if key == "target" and not (
        isinstance(value, list) and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in value)
    ):
        raise ConfigError(f"{label}: expected a list of numbers")
    if key == "trajectory" and not isinstance(value, str):
        raise ConfigError(f"{label}: expected str, got {type(value).__name__}")
    if key in _CHOICES and value not in _CHOICES[key]:
        raise ConfigError(f"{label}: must be one of {', '.join(_CHOICES[key])}, got {_brief(repr(value))}")


def make_config(scenario: dict | None, overrides: dict) -> RunConfig:
    """Defaults, then the scenario's keys, then the CLI flags that were given."""
    cfg = RunConfig()
    for source in (scenario or {}, overrides):
        if "target" in source and source["target"] is not None:
            cfg.trajectory = None
        if "trajectory" in source and source["trajectory"] is not None:
            cfg.target = None
        for key, value in source.items():
            if value is not None:
                setattr(cfg, key, value)
    if cfg.mode == "realtime":  # the step is one period of simulated time: time_scale / rate
        cfg.rate = _positive("rate", cfg.rate, MAX_RATE)
        cfg.time_scale = _positive("time_scale", cfg.time_scale, MAX_TIME_SCALE)
        cfg.dt = _positive("dt", cfg.dt, MAX_DT)
        step = cfg.time_scale / cfg.rate
        dt_given = any(source.get("dt") is not None for source in (scenario or {}, overrides))
        if dt_given and not math.isclose(cfg.dt, step, rel_tol=1e-9):
            raise ConfigError(f"dt: a realtime run steps time_scale / rate = {step:g} s, "
                              f"not {cfg.dt:g}; set rate or time_scale instead")
        if not step <= MAX_DT:
            raise ConfigError(f"rate: time_scale / rate is the realtime step, at most {MAX_DT:g} s; rate "
                              f"{cfg.rate:g} Hz with time_scale {cfg.time_scale:g} gives {step:g} s")
        cfg.dt = step
    return validate(cfg)


MAX_DISTRIBUTED_SEGMENTS = 200  # one OS process per segment
MAX_REALTIME_RATE = 1000.0  # Hz: a realtime plant's period must leave room for a bus round


def check_distributed(cfg: RunConfig) -> RunConfig:
    """What a distributed run (``concord up``, ``concord faults``) needs beyond :func:`validate`."""
    if cfg.segments > MAX_DISTRIBUTED_SEGMENTS:
        raise ConfigError(f"segments: at most {MAX_DISTRIBUTED_SEGMENTS} for a distributed run (one process each)")
    if cfg.mode == "realtime" and cfg.rate > MAX_REALTIME_RATE:
        raise ConfigError(f"rate: at most {MAX_REALTIME_RATE:g} Hz for a distributed realtime run, got {cfg.rate:g}: "
                          "one bus round of a tick takes milliseconds here (for a finer step, lockstep)")
    if cfg.controller != "consensus":
        raise ConfigError(f"controller: {cfg.controller} runs in one process only ('concord sim'); "
                          "a distributed run is the consensus law")
    return cfg

