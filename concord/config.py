"""Run configuration: defaults, scenario TOML files and CLI overrides, all validated."""

from __future__ import annotations

import decimal
import json
import math
import os
import re
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from bus_config import defaults as D
from bus_config.defaults import (
    param_problem,
    path_laplacian_lambda_max,
    realtime_step_problem,
    run_length_problem,
)
from bus_config.node.files import read_text_limited
from bus_config.node.text import brief, unknown_key
from bus_config.wire import codec
from plant.pcc import base_problem, integrator_problem
from plant.robot import KEYS as ROBOT_KEYS
from plant.robot import Robot
from plant.robot import from_mapping as robot_from_mapping
from plant.robot_file import load as load_robot
from segment_agent.shape import null_stability_bound
from tip_leader.trajectories import BUILTIN, WaypointError, validate_waypoints
from tip_leader.trajectory_file import resolve_trajectory

AUTO_PROBE_GAIN = 1e-9  # 1/s: --gain auto's stand-in while the other fields are checked (it binds no bound)
RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")  # a run directory's name, never a path


class ConfigError(ValueError):
    """Bad input: the message names the field and the reason, on one line (``field: reason``)."""

    @property
    def field(self) -> str:
        """The field the message names first (a scenario key, a flag, or ``scenario FILE``)."""
        return str(self).split(":", 1)[0]


@dataclass
class RunConfig:
    """Everything a run needs; units cm, s, rad."""

    name: str = "default"
    description: str = ""
    segments: int = D.SEGMENTS
    segment_length: float = D.SEGMENT_LENGTH
    init_bend: float = D.INIT_BEND
    gain: float = D.GAIN
    gamma: float = D.GAMMA
    dt: float = D.DT
    duration: float = D.DURATION
    target: list[float] | None = field(default_factory=lambda: list(D.TARGET))
    trajectory: str | None = None
    spacing: float = D.SPACING
    integrator: str = D.INTEGRATOR
    controller: str = D.CONTROLLER
    # distributed run
    mode: str = D.MODE
    rate: float = D.RATE
    time_scale: float = D.TIME_SCALE
    faults: list[str] = field(default_factory=list)
    repair: str = D.REPAIR
    # the robot and its shape
    shape: str = D.SHAPE
    shape_gain: float = D.SHAPE_GAIN
    robot: str | dict | None = None  # a robot description: a file (robots/NAME.toml) or a [robot] table
    # what the description says (plant/robot.py); without one: equal arcs of segment_length, no limits
    lengths: list[float] | None = None  # each segment's arc length at the start, cm
    length_limits: list[list[float]] | None = None  # each segment's [L_min, L_max] of its chord, cm
    bend_limit: float | None = None  # rad
    clamped_base: bool = True
    robot_name: str = ""  # the description's own name (its name key), kept in a run directory's robot.json
    # the plant: the paper's (kinematic: three rates per segment) or a PCC robot's (two per arc; docs/design.md,
    # "PCC plant"), on which each agent realises the law with the frame rate relayed exact, late or not (naive)
    plant: str = D.PLANT
    realise: str = D.REALISE

    @property
    def ticks(self) -> int:
        return round(self.duration / self.dt)

    @property
    def initial_length(self) -> float:
        return float(sum(self.start_lengths()))

    def start_lengths(self) -> list[float]:
        """Every segment's arc length at the start."""
        return list(self.lengths) if self.lengths is not None else [self.segment_length] * self.segments

    def robot_model(self) -> Robot:
        """The robot the run drives (plant/robot.py)."""
        limits = tuple((float(lo), float(hi)) for lo, hi in self.length_limits) if self.length_limits else None
        return Robot(tuple(self.start_lengths()), limits, self.bend_limit, self.clamped_base, self.robot_name)

    def waypoints(self, base_dir: Path | None = None) -> np.ndarray:
        """The leader's waypoint list: the point target, or the trajectory's points (in the plane z = 0 for a
        PCC plant, which is planar)."""
        points = self._waypoints(base_dir)
        if self.plant == "pcc" and np.any(points[:, 2] != 0.0):
            off = np.flatnonzero(points[:, 2])
            what = "target" if self.trajectory is None else f"trajectory {self.trajectory}"
            which = "" if self.trajectory is None else \
                f"waypoint {off[0] + 1}{f' (and {len(off) - 1} more)' if len(off) > 1 else ''}, "
            raise ConfigError(f"{what}: the PCC plant is planar, a point off its plane z = 0 it cannot reach "
                              f"({which}z = {points[off[0], 2]:g}); give z = 0")
        return points

    def _waypoints(self, base_dir: Path | None) -> np.ndarray:
        if self.trajectory is not None:
            if (missing := trajectory_missing(self.trajectory, base_dir)) is not None:
                raise ConfigError(f"trajectory {missing}")
            path = trajectory_path(self.trajectory, base_dir)
            if Path(path).suffix.lower() == ".toml" and Path(path).is_file():
                kind = ("a robot description: --robot-file" if is_robot_description(Path(path)) else
                        "a scenario: concord sim|up")
                raise ConfigError(f"trajectory {self.trajectory}: a TOML file, not waypoints (a .csv or .json); it is "
                                  f"{kind} {self.trajectory}")
            try:
                return resolve_trajectory(path, self.initial_length, self.spacing)
            except WaypointError as exc:  # a waypoint file's error (it names the file) named as the trajectory's
                raise ConfigError(f"trajectory {exc}" if _is_file_ref(self.trajectory) else str(exc)) from None
        assert self.target is not None
        try:
            return validate_waypoints(np.array([self.target], dtype=float), "target")
        except WaypointError as exc:  # e.g. a coordinate beyond the bound
            raise ConfigError(str(exc)) from None

    def to_dict(self) -> dict:
        return asdict(self)


def robot_reach(cfg: RunConfig) -> float:
    """How far from the base (the origin) the tip gets with no segment past its length, cm: the tip is the sum of
    the global chords (eq. 21), so at most the sum of the chords' upper limits (``length_limits``), or else of
    the arcs' start lengths (a chord is at most its arc, laid straight)."""
    if cfg.length_limits:
        return float(sum(hi for _, hi in cfg.length_limits))
    return cfg.initial_length


def chord_limits(cfg: RunConfig) -> list[tuple[float, float]] | None:
    """Each segment's shortest and longest chord, cm, by its length limits; None without limits.

    The paper's model limits the chords themselves. The PCC plant limits its arcs, and an arc ``L`` bent by
    ``a`` has the chord ``L sin(a/2) / (a/2)`` (eq. 1's ``sinc``), falling as it bends: its chord is at most the
    longest arc, and at least the shortest arc at the largest bend (``bend_limit``; a full turn, 2 pi, without).
    """
    if not cfg.length_limits:
        return None
    if cfg.plant != "pcc":
        return [(float(lo), float(hi)) for lo, hi in cfg.length_limits]
    half = min(cfg.bend_limit if cfg.bend_limit is not None else 2 * math.pi, 2 * math.pi) / 2
    shrink = math.sin(half) / half
    return [(float(lo) * shrink, float(hi)) for lo, hi in cfg.length_limits]


def consensus_chord(target: np.ndarray, segments: int) -> float:
    """The length of every global chord at the law's end, cm: the consensus puts each at ``p_d / N`` (eq. 33:
    every chord alike, their sum the target, eq. 21)."""
    return float(np.linalg.norm(np.asarray(target, dtype=float))) / segments


def farthest_waypoint(waypoints: np.ndarray) -> tuple[int, float] | None:
    """The index of the waypoint farthest from the base and its distance, cm; None for no waypoint."""
    if len(waypoints) == 0:
        return None
    distances = np.linalg.norm(np.asarray(waypoints, dtype=float), axis=1)
    index = int(np.argmax(distances))
    return index, float(distances[index])


def _is_file_ref(ref: str) -> bool:
    """A trajectory that names a waypoint file (not a built-in name; an unknown name the loader refuses)."""
    return ref not in BUILTIN and Path(ref).suffix.lower() in (".csv", ".json")


def trajectory_path(ref: str, base_dir: Path | None) -> str:
    """Where a trajectory file is read: a relative path beside the scenario (in ``base_dir``) if it is there,
    else as given (from the current directory)."""
    if base_dir is not None and _is_file_ref(ref) and not Path(ref).is_absolute():
        candidate = base_dir / ref
        if candidate.exists():
            return str(candidate)
    return ref


def trajectory_missing(ref: str, base_dir: Path | None) -> str | None:
    """For a trajectory file that is nowhere :func:`trajectory_path` looks: what it says, naming each place."""
    if not _is_file_ref(ref) or Path(trajectory_path(ref, base_dir)).exists():
        return None
    return nowhere(ref, base_dir)


def nowhere(ref: str, base_dir: Path | None) -> str:
    """A scenario's file (a trajectory, a robot description) found in neither place it is looked for, beside the
    scenario (``base_dir``) and in the current directory: what it says, naming each place."""
    here = Path(ref).absolute()
    if base_dir is None or Path(ref).is_absolute():
        return f"{ref}: no such file ({here})"
    beside = (base_dir / ref).absolute()
    if beside == here:
        return f"{ref}: no such file in the scenario's directory, which is the current one ({here})"
    return f"{ref}: no such file beside the scenario ({beside}) nor in the current directory ({here})"


def _check_trajectory_found(cfg: RunConfig, base_dir: Path | None) -> None:
    """A scenario's (``base_dir``: its directory) trajectory file that is in neither place it is looked for is
    refused while the scenario is read, where its file is named (a caller without ``base_dir`` reads the waypoints
    later: :meth:`RunConfig.waypoints` says it then)."""
    if base_dir is not None and isinstance(cfg.trajectory, str):
        if (missing := trajectory_missing(cfg.trajectory, base_dir)) is not None:
            raise ConfigError(f"trajectory {missing}")


def config_event_detail(cfg: RunConfig, *, robot: str, cmd_timeout: float, stale: float,
                        record: str | os.PathLike[str] | None, source: str) -> dict[str, Any]:
    """The detail of a run's ``config`` event: its configuration, the plant's timing and where it is recorded.

    The one builder of it (pure), for ``concord up`` (``concord.launch.launcher``) and an in-process run
    (``concord.sim.loopback``) alike, so that ``concord resim`` and ``concord.analysis.runlog`` read the same
    keys whichever wrote the recording; ``source`` names which did.
    """
    return {**cfg.to_dict(), "robot": robot, "cmd_timeout": cmd_timeout, "stale": stale, "ticks": cfg.ticks,
            "initial_length": cfg.initial_length, "record": str(record) if record else None, "source": source}


_CHOICES = {
    "shape": D.RUN_PARAMS["shape"].choices,
    "integrator": D.RUN_PARAMS["integrator"].choices,
    "controller": D.CONTROLLERS,
    "mode": D.RUN_PARAMS["mode"].choices,
    "repair": D.REPAIRS,
    "plant": D.PLANTS,
    "realise": D.REALISATIONS,
}


#: a config event's fields beside the configuration, at their longest: the name of the robot's keys, a
#: recording's path (PATH_MAX bytes, each one escaped in JSON) and the plant's two times in full precision
_LONGEST_EXTRAS: dict[str, Any] = {"robot": "r" * 64, "cmd_timeout": -1.2345678901234567e-300,
                                   "stale": -1.2345678901234567e-300, "record": "\u00e9" * 4096,
                                   "source": "concord sim"}


def config_event_problem(cfg: RunConfig) -> str | None:
    """Why a run cannot announce its configuration (``field: reason``, the field the description or the robot,
    whichever takes more of it), or None: its ``config`` event (:func:`config_event_detail`), wherever it is
    recorded, would be longer than an event's detail may be (``MAX_DETAIL``), so that every core and reader would
    refuse it and a recording would have no configuration."""
    size = len(codec.detail_text(config_event_detail(cfg, **_LONGEST_EXTRAS)))
    if size <= D.MAX_DETAIL:
        return None
    described = len(codec.detail_text({"description": cfg.description}))
    field, fix = (("description", "give a shorter one") if 2 * described > size else
                  ("robot", "give a robot description of fewer segments"))
    return (f"{field}: the run's configuration takes {size} characters as its config event, more than the "
            f"{D.MAX_DETAIL} an event carries (the description {described}, the robot's {cfg.segments} arcs and their "
            f"limits most of the rest): {fix}")


def check_config_event(cfg: RunConfig) -> None:
    """:func:`config_event_problem` as a refusal (ConfigError), where a run's recorder is sent its config event."""
    if (problem := config_event_problem(cfg)) is not None:
        raise ConfigError(problem)


def _brief(value: object) -> str:
    """``value`` for an error message: at most 40 characters (a 400-digit integer stays one short line)."""
    return brief(str(value))


def _param(name: str, value: object) -> float:
    """Run parameter ``name`` as a float, checked by its one rule (``bus_config.defaults.param_problem``)."""
    problem = param_problem(name, value)
    if problem:
        raise ConfigError(f"{name}: {problem}, got {_brief(value)}")
    return float(value)  # type: ignore[arg-type]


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


STABLE_STEP = D.STABLE_STEP


def _below(x: float) -> float:
    """``x`` to four significant digits, rounded down: a figure "below" it is below ``x`` too."""
    return _four(x, decimal.ROUND_FLOOR)


def _above(x: float) -> float:
    """``x`` to four significant digits, rounded up: a figure "above" it is above ``x`` too."""
    return _four(x, decimal.ROUND_CEILING)


def _four(x: float, rounding: str) -> float:
    """``x`` (finite, > 0) to four significant digits, rounded as ``rounding`` (a ``decimal`` rounding)."""
    return float(decimal.Context(prec=4, rounding=rounding).create_decimal(x))


def _check_stable(cfg: RunConfig) -> None:
    """The discrete law must decay: the tip error (rate K, eq. 24) and the consensus (rates up to
    ``lambda_max`` of the Laplacian, eq. 33) each need ``rate x dt`` below the integrator's bound; the refusal
    gives the step (or, in realtime, the rate and time_scale that make it) that would do, rounded to the safe side,
    and a gain only where a lower gain alone would do (``lambda_max`` does not depend on it)."""
    limit = STABLE_STEP.get(cfg.integrator)
    if limit is None:
        return  # an unknown integrator is named by the choices check
    lam = path_laplacian_lambda_max(cfg.segments)
    by_gain = cfg.gain > lam  # on a tie the consensus binds: no gain alone would do
    fastest, what = (cfg.gain, "gain K") if by_gain else (lam, "lambda_max of the consensus")
    if fastest * cfg.dt < limit:
        return
    step = limit / fastest  # the longest stable step, s (exclusive)
    if cfg.mode == "realtime":  # dt = time_scale / rate
        field = "rate and time_scale"
        rate = _above(cfg.time_scale / step)
        most = f" (a distributed run: at most {D.MAX_REALTIME_RATE:g} Hz)" if rate >= D.MAX_REALTIME_RATE else ""
        faster = "" if rate >= D.MAX_RATE else f"a rate above {rate:g} Hz{most} or "  # none a rate can be
        fix = (f"give {faster}a time_scale below {_below(cfg.rate * step):g} (dt = time_scale / rate below "
               f"{_below(step):g} s)")
    else:
        field = "dt"
        fix = f"give a dt below {_below(step):g} s"
    if by_gain:
        field = "gain, rate and time_scale" if cfg.mode == "realtime" else "gain and dt"
        if lam * cfg.dt < limit:  # a lower gain alone would do
            fix += f", or a gain below {_below(limit / cfg.dt):g} 1/s"
    raise ConfigError(f"{field}: {what} = {fastest:g} 1/s times dt = {cfg.dt:g} s is {fastest * cfg.dt:g}, not "
                      f"below {limit:g} ({cfg.integrator}): the discrete law would diverge; {fix}")


def _check_shape_stable(cfg: RunConfig) -> None:
    """Shape continuity's null-space rule decays its junction mismatches at ``k_s M M^T``: an Euler step of it
    is stable for ``dt k_s lambda_max(M M^T) < 2`` (segment_agent/shape.py)."""
    if cfg.shape != "continuous" or cfg.controller != "consensus":  # the centralized baseline has no shape term
        return
    lam = null_stability_bound(cfg.segments, cfg.clamped_base)
    limit = STABLE_STEP["euler"]  # the null turns are an Euler step of their own in every integrator
    if cfg.dt * cfg.shape_gain * lam >= limit:
        raise ConfigError(f"shape_gain and dt: k_s = {cfg.shape_gain:g} 1/s (continuous shapes) at dt = {cfg.dt:g} s "
                          f"gives dt k_s lambda_max = {cfg.dt * cfg.shape_gain * lam:.4g} (lambda_max(M M^T) = "
                          f"{lam:.4g}), not below {limit:g}: the junctions would not settle; give a shape_gain below "
                          f"{limit / (cfg.dt * lam):.4g}, or --shape free")


def validate(cfg: RunConfig) -> RunConfig:
    """Check every field; raise ConfigError naming the first bad one."""
    problem = param_problem("segments", cfg.segments)
    if problem:
        raise ConfigError(f"segments: {problem}, got {_brief(repr(cfg.segments))}")
    for name in ("segment_length", "init_bend", "gain", "gamma", "dt", "duration", "spacing", "rate", "time_scale",
                 "shape_gain"):
        setattr(cfg, name, _param(name, getattr(cfg, name)))
    if cfg.mode == "realtime" and cfg.integrator != "euler":
        raise ConfigError("integrator: realtime mode integrates with euler (zero-order hold)")
    _check_stable(cfg)
    _check_shape_stable(cfg)
    if cfg.gamma > D.MAX_GAMMA_FRACTION * cfg.initial_length:  # a radius the size of the robot: every run "converges"
        made = (f"{cfg.segments} segments of segment_length {cfg.segment_length:g} cm" if cfg.lengths is None else
                f"the robot description's {cfg.segments} arcs")
        raise ConfigError(f"gamma: {_brief(cfg.gamma)} cm is more than {D.MAX_GAMMA_FRACTION:g} of the robot's "
                          f"length ({cfg.initial_length:g} cm: {made}): every run would count as converged; give a "
                          "smaller gamma or a longer robot")
    if (problem := run_length_problem(cfg.duration, cfg.dt)) is not None:
        raise ConfigError(f"duration: {problem}")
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
    if not RUN_NAME.fullmatch(cfg.name):
        raise ConfigError(
            f"name: {cfg.name[:40]!r} is not a run name (1-64 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit; it names the run's directory)"
        )
    if not isinstance(cfg.faults, list) or not all(isinstance(f, str) for f in cfg.faults):
        raise ConfigError("faults: expected a list of fault specs")
    _check_pcc(cfg)
    return cfg


def _check_pcc(cfg: RunConfig) -> None:
    """What the PCC plant needs: Euler (its stops hold a step), the consensus law, a clamped base, a planar
    target (a trajectory's points are checked as they are read: ``RunConfig.waypoints``)."""
    if cfg.plant != "pcc":
        return
    if (problem := integrator_problem(cfg.integrator)) is not None:
        raise ConfigError(f"integrator: {problem}")
    if cfg.controller != "consensus":
        raise ConfigError(f"controller: the PCC plant runs the consensus law, not {cfg.controller}")
    if (problem := base_problem(cfg.clamped_base)) is not None:
        raise ConfigError(f"robot: {problem}")
    if cfg.target is not None and cfg.target[2] != 0.0:
        raise ConfigError(f"target: the PCC plant is planar, a target off its plane z = 0 it cannot reach "
                          f"(z = {cfg.target[2]:g}); give X Y")


_TYPES = {f.name: f.type for f in fields(RunConfig)}


#: the keys only a robot description has (``plant.robot.KEYS`` less those a scenario has too)
ROBOT_ONLY_KEYS = frozenset(ROBOT_KEYS) - {"name", "description", "segments"}


def _a_robot_description(data: dict) -> bool:
    """Whether a file read as a scenario is a robot description's: every key one of its, some only its."""
    return set(data) <= set(ROBOT_KEYS) and bool(set(data) & ROBOT_ONLY_KEYS)


def is_robot_description(path: Path) -> bool:
    """Whether a TOML file is a robot description (:func:`_a_robot_description`); False for one that cannot be
    read or parsed, which :func:`load_scenario` then names."""
    try:
        data = tomllib.loads(read_text_limited(path, D.MAX_SCENARIO_BYTES))
    except (ValueError, RecursionError):  # TOMLDecodeError is a ValueError
        return False
    return _a_robot_description(data)


#: files a scenario may be mistaken for, by their ending: what each is, and what takes it
_OTHER_FILES = {".mcap": ("an MCAP recording", "concord report|replay|resim"),
                ".rrd": ("a Rerun recording", ".venv/bin/rerun"),
                ".npz": ("a series of concord sim --out", "concord report (its directory)"),
                ".csv": ("a waypoint file", "--trajectory"),
                ".json": ("a waypoint file", "--trajectory")}


def other_file_hint(path: Path, instead: str) -> str:
    """``; it is a waypoint file, not a scenario: --trajectory FILE`` for a file of another kind given as
    ``instead`` (a scenario, a robot description); "" for any other, and for a JSON file that holds an object but
    ``waypoints`` (a robot description may be JSON, as a run directory keeps one)."""
    if path.suffix.lower() == ".json" and path.is_file():
        try:
            data = json.loads(read_text_limited(path, D.MAX_ROBOT_FILE_BYTES))
        except (OSError, ValueError, RecursionError):
            return ""
        if not (isinstance(data, list) or (isinstance(data, dict) and set(data) == {"waypoints"})):
            return ""
    if path.suffix.lower() in _OTHER_FILES and path.is_file():
        what, takes = _OTHER_FILES[path.suffix.lower()]
        return f"; it is {what}, not {instead}: {takes} {path}"
    return ""


def _directory_hint(path: Path) -> str:
    """What a directory or a file given as a scenario may be meant for: a run's directory (report, replay, resim),
    a suite's, a recording."""
    from concord.launch.run_dir import RUN_MARKS, run_files_in

    if other := other_file_hint(path, "a scenario"):
        return other
    if not path.is_dir():
        return ""
    if run_files_in(path, RUN_MARKS) or (path / "run.mcap").is_file():
        return f"; it is a run's directory: concord report|replay|resim {path}"
    tomls = sorted(path.glob("*.toml"))
    if tomls and all(is_robot_description(f) for f in tomls):
        return "; a directory of robot descriptions: give one of them as --robot-file FILE"
    if tomls:
        return f"; a directory of scenarios: give one of them, or run them as a fault suite (concord faults {path})"
    return ""


def load_scenario(path: str | Path) -> tuple[dict, Path]:
    """Read a scenario TOML file into a dict of RunConfig keys; unknown keys are errors."""
    path = Path(path)
    try:
        text = read_text_limited(path, D.MAX_SCENARIO_BYTES)
    except ValueError as exc:  # missing, a directory, a FIFO or device, too large, not UTF-8
        raise ConfigError(f"scenario {path}: {exc}{_directory_hint(path)}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"scenario {path}: not valid TOML ({exc}){_directory_hint(path)}") from None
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
    if _a_robot_description(data):
        raise ConfigError(f"scenario {path}: a robot description, not a scenario (its keys "
                          f"{', '.join(sorted(set(data) & ROBOT_ONLY_KEYS))}): give it as --robot-file {path}, or as "
                          f"robot = \"{path}\" in a scenario")
    for key, value in data.items():
        if key not in _TYPES and key in D.RUN_PARAMS:  # a process's setting, not the run's
            flag = D.RUN_PARAMS[key].flag
            where = (f"the plant process's own ({flag} of python -m plant)" if key in D.PLANT_ONLY_PARAMS else
                     f"a flag of concord up ({flag})")
            raise ConfigError(f"scenario {path}: {key} is no scenario key: it is {where}")
        if key not in _TYPES:
            raise ConfigError(f"scenario {path}: {unknown_key(key, SCENARIO_KEYS)}")
        _check_type(f"scenario {path}: {key}", key, value)
    if "target" in data and "trajectory" in data:
        raise ConfigError(f"scenario {path}: target and trajectory: give one, not both")
    if "name" not in data and RUN_NAME.fullmatch(path.stem):
        data["name"] = path.stem  # its run directories are named for the file, not "default"
    return data, path.parent


#: the run's keys a robot description sets (:func:`apply_robot`), never a scenario
DESCRIPTION_KEYS = ("lengths", "length_limits", "bend_limit", "clamped_base", "robot_name")
#: a scenario's keys: RunConfig's fields but those only a robot description sets
SCENARIO_KEYS = tuple(k for k in _TYPES if k not in DESCRIPTION_KEYS)


def is_auto(value: object) -> bool:
    """``gain = "auto"`` (any case, as ``--gain auto``): the gain is :func:`auto_gain`'s."""
    return isinstance(value, str) and value.strip().lower() == "auto"


def _check_type(label: str, key: str, value: object) -> None:
    if key == "gain" and is_auto(value):
        return
    kind = _TYPES[key]
    ok = {
        "int": isinstance(value, int) and not isinstance(value, bool),
        "float": isinstance(value, (int, float)) and not isinstance(value, bool),
        "str": isinstance(value, str),
    }
    if kind in ok and not ok[kind]:
        also = ' or "auto"' if key == "gain" else ""
        raise ConfigError(f"{label}: expected {kind}{also}, got {type(value).__name__}")
    if key == "target" and not (
        isinstance(value, list) and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in value)
    ):
        raise ConfigError(f"{label}: expected a list of numbers")
    if key == "robot" and not isinstance(value, (str, dict)):
        raise ConfigError(f"{label}: expected a file name or a [robot] table, got {type(value).__name__}")
    if key in DESCRIPTION_KEYS:
        raise ConfigError(f"{label}: set by a robot description (robot = \"robots/NAME.toml\" or a [robot] table)")
    if key == "trajectory" and not isinstance(value, str):
        raise ConfigError(f"{label}: expected str, got {type(value).__name__}")
    if key in _CHOICES and value not in _CHOICES[key]:
        raise ConfigError(f"{label}: must be one of {', '.join(_CHOICES[key])}, got {_brief(repr(value))}")


def read_robot(ref: str | dict, base_dir: Path | None, segments: int | None,
               segments_from: str | None = None, from_scenario: bool = True) -> Robot:
    """A robot description from a file or a ``[robot]`` table; ConfigError naming the field otherwise.
    ``segments``: the count the run was given, if it was; ``segments_from``: who gave it (``--segments 5``);
    ``from_scenario``: the scenario's ``robot`` (a file found nowhere names the places it was looked for), not
    ``--robot-file``'s (its loader names the file)."""
    try:
        if isinstance(ref, dict):
            return robot_from_mapping(ref, segments, "robot", segments_from)
        path = Path(ref)
        if not path.is_absolute() and base_dir is not None and (base_dir / path).exists():
            path = base_dir / path
        if from_scenario and base_dir is not None and not path.exists():  # say where it was looked for
            raise ConfigError(f"robot: {nowhere(ref, base_dir)}")
        return load_robot(path, segments, segments_from)
    except ValueError as exc:
        if not isinstance(ref, dict) and (keys := _scenario_keys_of(Path(path))):
            raise ConfigError(f"robot {path}: a scenario, not a robot description (its keys {', '.join(keys)}): "
                              f"run it as concord up {path}") from None
        raise ConfigError(f"{exc}{'' if isinstance(ref, dict) else other_file_hint(Path(path), 'a robot description')}"
                          ) from None


def _scenario_keys_of(path: Path) -> list[str]:
    """A file given as a robot description that is a scenario's: the keys only a scenario has (none: it is not
    one, or it cannot be read, which the robot's loader said)."""
    try:
        data = tomllib.loads(read_text_limited(path, D.MAX_ROBOT_FILE_BYTES))
    except (OSError, ValueError, RecursionError):
        return []
    own = set(data) - set(ROBOT_KEYS)
    if not own or set(data) & ROBOT_ONLY_KEYS or not own <= {*_TYPES, "faults", "robot"}:
        return []
    return sorted(own)[:4]


def apply_robot(cfg: RunConfig, robot: Robot) -> None:
    """The description's lengths, limits and base onto the run."""
    cfg.segments = robot.segments
    cfg.lengths = list(robot.lengths)
    cfg.length_limits = [list(pair) for pair in robot.length_limits] if robot.length_limits else None
    cfg.bend_limit = robot.bend_limit
    cfg.clamped_base = robot.clamped_base
    cfg.robot_name = robot.name


def make_config(scenario: dict | None, overrides: dict, base_dir: Path | None = None) -> RunConfig:
    """Defaults, then the scenario's keys, then the CLI flags that were given; then the robot description."""
    cfg = RunConfig()
    for source in (scenario or {}, overrides):
        if "target" in source and source["target"] is not None:
            cfg.trajectory = None
        if "trajectory" in source and source["trajectory"] is not None:
            cfg.target = None
        for key, value in source.items():
            if value is not None:
                setattr(cfg, key, value)
    if cfg.robot is not None:
        given = any(source.get("segments") is not None for source in (scenario or {}, overrides))
        who = (f"--segments {_brief(cfg.segments)}" if overrides.get("segments") is not None
               else f"the scenario's segments = {_brief(cfg.segments)}")
        apply_robot(cfg, read_robot(cfg.robot, base_dir, cfg.segments if given else None, who,
                                    from_scenario=overrides.get("robot") is None))
    _check_trajectory_found(cfg, base_dir)
    if cfg.mode == "realtime":  # the step is one period of simulated time: time_scale / rate
        cfg.rate = _param("rate", cfg.rate)
        cfg.time_scale = _param("time_scale", cfg.time_scale)
        cfg.dt = _param("dt", cfg.dt)
        step = cfg.time_scale / cfg.rate
        dt_given = any(source.get("dt") is not None for source in (scenario or {}, overrides))
        if dt_given and not math.isclose(cfg.dt, step, rel_tol=1e-9):
            raise ConfigError(f"dt: a realtime run steps time_scale / rate = {step:g} s, "
                              f"not {cfg.dt:g}; set rate or time_scale instead")
        if (problem := realtime_step_problem(cfg.rate, cfg.time_scale)) is not None:
            raise ConfigError(f"rate: {problem}")
        cfg.dt = step
    if is_auto(cfg.gain):  # --gain auto, or gain = "auto" in the scenario
        # every other field first, with a gain too small to bind anything: the bound needs a sound step and robot
        validate(replace(cfg, gain=AUTO_PROBE_GAIN))
        cfg.gain = auto_gain(cfg, base_dir)
    return validate(cfg)


def gain_limits(cfg: RunConfig, base_dir: Path | None = None, field: str = "gain") -> Any:
    """The largest K that keeps every chord inside the robot's length limits (concord/analysis/gains.py);
    ``field`` names what asked for it in an error (``--gain auto``'s ``gain``, or ``concord gains``)."""
    from concord.analysis.gains import gain_bound
    from plant.kinematics import global_chords, initial_state

    if cfg.plant == "pcc":  # its chords are no segment lengths, and its stops hold the arcs whatever the gain
        raise ConfigError(f"{field}: the gain bound keeps the paper's plant's chords inside their length limits; a "
                          "PCC robot's limits bound its arcs, held at their stops: give a gain (concord domain maps "
                          "the PCC plant's gains)")
    robot = cfg.robot_model()
    if robot.length_limits is None:
        given = f"the robot description {robot.name} has no length_limits" if cfg.robot_name else \
            "the run has no robot description"
        raise ConfigError(f"{field}: a gain bound needs length limits, and {given}: give one with length_limits "
                          "(robot = \"robots/NAME.toml\", or --robot-file)")
    p, R = initial_state(cfg.segments, np.array(cfg.start_lengths()), cfg.init_bend)
    limit = STABLE_STEP[cfg.integrator]  # a validated configuration's integrator
    if path_laplacian_lambda_max(cfg.segments) * cfg.dt >= limit:
        _check_stable(cfg)  # names the step that no gain makes stable
    k_max = 0.999 * limit / cfg.dt  # just inside the step's bound
    return gain_bound(global_chords(p, R), cfg.waypoints(base_dir), cfg.gamma, robot.limits_arrays(), k_max=k_max,
                      duration=cfg.duration)


def auto_gain(cfg: RunConfig, base_dir: Path | None) -> float:
    """``--gain auto``: D.GAIN_MARGIN of :func:`gain_limits`'s bound; ConfigError when no gain keeps the chords in."""
    bound = gain_limits(cfg, base_dir)
    if bound.gain is None:
        raise ConfigError(f"gain: {bound.no_gain()}")
    return D.GAIN_MARGIN * bound.gain


MAX_DISTRIBUTED_SEGMENTS = D.MAX_DISTRIBUTED_SEGMENTS
MAX_REALTIME_RATE = D.MAX_REALTIME_RATE


#: what a fault suite's runs take that ``concord up``'s do not (concord/faults/suite.py ``run_suite``): said in
#: ``concord faults --help`` and under the suite's table
SUITE_TIMEOUT = (f"Every run's command timeout is {D.FAULT_CMD_TIMEOUT:g} s, not concord up's {D.CMD_TIMEOUT:g} s "
                 "(--cmd-timeout's default), so that a stopped or frozen agent is held still and detected sooner")


def distributed_segments_problem(segments: int) -> str | None:
    """What is wrong with ``segments`` for a distributed run (one process each), or None; the caller names the
    field (``segments`` of a scenario, ``--segments`` of ``up`` or ``bench``)."""
    if not 1 <= segments <= MAX_DISTRIBUTED_SEGMENTS:
        return (f"must be between 1 and {MAX_DISTRIBUTED_SEGMENTS} for a distributed run (one process each), "
                f"got {segments}")
    return None


def check_distributed(cfg: RunConfig) -> RunConfig:
    """What a distributed run (``concord up``, ``concord faults``) needs beyond :func:`validate`."""
    if (problem := distributed_segments_problem(cfg.segments)) is not None:
        raise ConfigError(f"segments: {problem}")
    if cfg.mode == "realtime" and cfg.rate > MAX_REALTIME_RATE:
        raise ConfigError(f"rate: at most {MAX_REALTIME_RATE:g} Hz for a distributed realtime run, got {cfg.rate:g}: "
                          "one bus round of a tick takes milliseconds here (for a finer step, lockstep)")
    if cfg.controller != "consensus":
        raise ConfigError(f"controller: {cfg.controller} runs in one process only ('concord sim'); "
                          "a distributed run is the consensus law")
    return cfg

