"""Every default, limit, timeout and exit code of concord, in one place (docs/design.md, "Defaults").

The run's parameters are a table (:data:`RUN_PARAMS`): the scenario keys and
``concord sim``/``up`` flags (``concord.config.RunConfig``), the processes'
flags and their ``CONCORD_*`` environment variables, and docker-compose's
settings are all read from it, so a default exists once.  The protocol's
timing constants follow; the processes and the cores import them from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

# ------------------------------------------------------------------ the robot and the run


@dataclass(frozen=True)
class Param:
    """One run parameter: its scenario key (``name``), default, environment variable and meaning."""

    name: str
    default: Any
    env: str
    help: str
    choices: tuple[str, ...] = ()

    @property
    def flag(self) -> str:
        """``--segment-length`` for ``segment_length``."""
        return "--" + self.name.replace("_", "-")


ROBOT = "arm"
SEGMENTS = 5
SEGMENT_LENGTH = 1.0  # cm
INIT_BEND = 0.3  # rad
GAIN = 0.764  # K, 1/s (the paper's fast case, 2 lambda_2 for N = 5)
GAMMA = 0.01  # cm
DT = 0.01  # s
DURATION = 40.0  # s of simulated time
TARGET = (-1.5, 3.5, 0.0)  # cm
SPACING = 1.0  # cm between the waypoints of a built-in trajectory
INTEGRATOR = "euler"
MODE = "lockstep"
RATE = 100.0  # Hz, realtime
TIME_SCALE = 1.0  # simulated s per wall s, realtime
CMD_TIMEOUT = 1.0  # s, lockstep: a live agent silent this long is held still for the round
STALE = 0.1  # s, realtime: a command older than this counts as zero (never under STALE_PERIODS periods)
START_TIMEOUT = 60.0  # s the plant waits for every agent and the leader (and the recorder) before tick 0
MAX_DELAY = 3600.0  # s: the longest delay a delay fault may hold a process's messages back
FAULT_CMD_TIMEOUT = 0.5  # s, concord faults: a run's command timeout, so a dead or frozen agent is seen soon
CLAIM_HOLD = 5.0  # s a slot claimed by an --index auto agent stays reserved until its token appears
SHAPE = "continuous"  # continuous: tangent continuity through each segment's null space; free: the paper's law as is
SHAPE_GAIN = 5.0  # k_s, 1/s, of shape continuity (stable while dt k_s lambda_max(M M^T) < 2)
REALISE = "exact"  # on a PCC plant, how an agent realises the law: the frame rate relayed within the tick
REALISATIONS = ("exact", "late", "naive")  # ... within the tick, a tick late, or not at all (naive: no convergence)
PLANT = "kinematic"  # the paper's plant (three rates per segment); pcc: a PCC robot's (two rates per arc)
PLANTS = ("kinematic", "pcc")
CONTROLLER = "consensus"  # concord sim: the decentralized law; centralized: the resolved-rate baseline
CONTROLLERS = ("consensus", "centralized")
REPAIR = "none"  # how a dead segment's neighbours go on: none, or bridge (they sum over each other)
REPAIRS = ("none", "bridge")
#: the settings of the processes beside RUN_PARAMS, each with its environment variable (its flag's default)
ENV_PLANT = "CONCORD_PLANT"  # --plant of the plant and of every agent
ENV_REALISE = "CONCORD_REALISE"  # an agent's --realise
ENV_REPAIR = "CONCORD_REPAIR"  # the plant's --bridge: bridge
ENV_BASE = "CONCORD_BASE"  # an agent's --free-base: free
RT_PRIORITY = 0  # the plant's SCHED_FIFO priority (0: the OS's default scheduling)
MAX_RT_PRIORITY = 99  # the highest SCHED_FIFO priority (Linux)

RUN_PARAMS: dict[str, Param] = {p.name: p for p in (
    Param("segments", SEGMENTS, "CONCORD_SEGMENTS", "N, the number of segments"),
    Param("segment_length", SEGMENT_LENGTH, "CONCORD_SEGMENT_LENGTH", "arc length of each segment at the start, cm"),
    Param("init_bend", INIT_BEND, "CONCORD_INIT_BEND", "bend angle of each segment at the start, rad"),
    Param("gain", GAIN, "CONCORD_GAIN", "K of Edot = -K E, 1/s"),
    Param("gamma", GAMMA, "CONCORD_GAMMA", "switch to the next waypoint once |E| < gamma, cm (eq. 7-9)"),
    Param("dt", DT, "CONCORD_DT", "lockstep step, simulated s (realtime steps time-scale / rate)"),
    Param("duration", DURATION, "CONCORD_DURATION", "simulated s to run"),
    Param("spacing", SPACING, "CONCORD_SPACING", "waypoint spacing of built-in trajectories, cm"),
    Param("integrator", INTEGRATOR, "CONCORD_INTEGRATOR", "lockstep integrator (realtime is euler)",
          ("euler", "rk4")),
    Param("mode", MODE, "CONCORD_MODE", "lockstep: the plant is the clock; realtime: a fixed wall-clock period",
          ("lockstep", "realtime")),
    Param("rate", RATE, "CONCORD_RATE", "realtime: plant rate, Hz"),
    Param("time_scale", TIME_SCALE, "CONCORD_TIME_SCALE", "realtime: simulated s per wall s"),
    Param("cmd_timeout", CMD_TIMEOUT, "CONCORD_CMD_TIMEOUT", "lockstep: hold a silent agent still after this many s"),
    Param("stale", STALE, "CONCORD_STALE", "realtime: a command older than this many wall s counts as zero"),
    Param("start_timeout", START_TIMEOUT, "CONCORD_START_TIMEOUT",
          "wall s to wait for every agent and the leader before tick 0"),
    Param("claim_hold", CLAIM_HOLD, "CONCORD_CLAIM_HOLD",
          "--index auto: s a claimed slot stays reserved until the claimer's token appears"),
    Param("shape", SHAPE, "CONCORD_SHAPE", "free: the paper's law; continuous: tangent continuity through each "
          "segment's null space", ("free", "continuous")),
    Param("shape_gain", SHAPE_GAIN, "CONCORD_SHAPE_GAIN", "k_s of shape continuity, 1/s"),
    Param("rt_priority", RT_PRIORITY, "CONCORD_RT_PRIORITY", "the plant's threads on SCHED_FIFO at this priority, "
          f"1-{MAX_RT_PRIORITY} (0: the OS's default scheduling; needs root, CAP_SYS_NICE or RLIMIT_RTPRIO)"),
)}

PLANT_ONLY_PARAMS = ("claim_hold",)  # of RUN_PARAMS, those only the plant process takes (concord up has no flag)

# ------------------------------------------------------------------ limits

MAX_SEGMENTS = 100_000  # segment indices run 1..MAX_SEGMENTS
MAX_DISTRIBUTED_SEGMENTS = 200  # one OS process per segment
PEER_MAX_SEGMENTS = 60  # above this, concord up takes the router topology (a peer mesh of N + 3 stalls)
MAX_TICKS = 100_000_000
MAX_DT = 10.0  # s
MAX_GAIN = 1.0e3  # 1/s
MAX_SHAPE_GAIN = 1.0e6  # 1/s: junctions settling within a microsecond, which no step a run takes keeps stable
MAX_SEGMENT_LENGTH = 1.0e4  # cm
MAX_RATE = 100_000.0  # Hz, an in-process realtime scenario's step included
MAX_REALTIME_RATE = 1000.0  # Hz: a distributed realtime plant's period must leave room for a bus round
MAX_TIME_SCALE = 1.0e4
MAX_COORD = 1.0e6  # cm from the base: waypoints and targets
MAX_WAYPOINTS = 100_000
MAX_CMD_RATE = 1.0e6  # |v| cm/s and |omega| rad/s beyond this are rejected as implausible; a term's u too
#: cm: a sensed or stated chord's, or the tip's, coordinates beyond this are no run's: far past any reach MAX_COORD
#: and the segments allow, however a run overshoots its target (K dt up to 2); a bound against overflow in the law
MAX_POSITION = 1.0e12
ROTATION_TOL = 1e-6  # the orthonormality and determinant checks on a message's rotations
MAX_STRING = 4096  # characters: the longest control string, target sender, or event kind or source
MAX_SENDER = 80  # characters of a target's or control's sender kept in logs and events
MAX_PAYLOAD = 8 * MAX_WAYPOINTS * 3 + 65536  # bytes: a longer payload is rejected before parsing
MAX_SCENARIO_BYTES = 1024 * 1024  # a scenario file (TOML) longer than this is refused unread
#: characters: the longest event detail; a run's ``config`` event carries its whole configuration, a robot's arcs
#: and limits among it (``concord.config.config_event_problem`` refuses a run whose event would be longer)
MAX_DETAIL = 2 * MAX_SCENARIO_BYTES
MAX_ROBOT_FILE_BYTES = 256 * 1024  # a robot description (TOML or JSON)
MAX_WAYPOINT_FILE_BYTES = 16 * 1024 * 1024  # a waypoint file (CSV or JSON): MAX_WAYPOINTS points and room
MAX_STAGE = 3  # the highest integrator stage of a round: RK4's four evaluations are stages 0..3
#: the stability bound of ``x' = -a x`` stepped at dt: ``a dt`` must stay below it (real-axis stability limit)
STABLE_STEP = {"euler": 2.0, "rk4": 2.785}
STALE_PERIODS = 2.5  # realtime: a command is never stale sooner than this many periods
NEAR_BASE_FRACTION = 0.01  # every waypoint nearer the base than this fraction of the robot's length: a note
MAX_GAMMA_FRACTION = 0.25  # gamma (the switching radius) is at most this fraction of the robot's length
GAIN_MARGIN = 0.95  # --gain auto: this fraction of the largest gain that keeps every chord inside its limits
SIGMA_DAMP = 0.05  # PCC realisation: the smallest singular value of J_f (cm) below which the solve is damped
MAX_DAMPING = 0.1  # cm: the PCC realisation's damping at a singular J_f
#: |a| below this: a PCC arc's J_f from its series, in the plant (plant.pcc) and in the agent's realisation
#: (segment_agent.realise) alike.  The trig forms lose about eps / |a| to cancellation, the series (to a^4) errs by
#: about a^6 / 5000: both near 1e-14 here, far below either alone at 1e-4 or 1e-1.
SERIES_BEND = 1e-2
#: points along each PCC arc, base to end, for the clearance between arcs (plant/pcc.py arc_clearance): the polyline
#: through them lies within (L / |a|) (1 - cos(a / 24)) of its arc, under 0.01 cm for an arc of 2.25 cm bent 4.4 rad
CLEARANCE_POINTS = 13
CLEARANCE_CHUNK = 4096  # pairs of arcs whose points are compared at a time (bounded memory at any N)
MAX_CREDS_SEGMENTS = 10_000  # concord creds writes credentials for at most this many segments

# ------------------------------------------------------------------ the protocol's timing

#: commands per segment that may wait for a plant fallen behind (older ones are dropped, the newest kept): a
#: lockstep round has at most one per segment outstanding, a realtime plant steps with the newest
CMD_KEEP_PER_SEGMENT = 4
RESEND_AFTER = 0.05  # s a lockstep round may wait before an agent re-sends its state (the leader its term)
MAX_RESEND_GAP = 1.0  # s: an agent's wait doubles after each re-send in one round, up to this
LEADER_MAX_RESENDS = 20  # per term; then the leader stays quiet until the next tip
MAX_AHEAD = 64  # hostile input: a tick this far past a source's newest is refused (node.guards.TickGuard)
RESYNC_AFTER = 3.0  # s without an accepted message before a source's ticks are taken afresh (a restarted plant)
RESTART_AFTER = 0.1  # s without a message before one of round (0, 0) starts a new run
MAX_BUFFERED_ROUNDS = 64  # lockstep rounds an agent buffers ahead per neighbour
MAX_NEIGHBOURS = 64  # distinct neighbours (bridging) an agent ever listens to
CLAIM_QUERY_TIMEOUT = 1.0  # s an --index auto agent waits for the plant's answers to one claim query
CLAIM_RETRY = (0.1, 1.0)  # s: the wait between claim queries doubles from the first to the second
JOIN_WAIT = 10.0  # s an agent's join event waits for a recorder's subscription to be known
NO_SENSE_WARNING = 10.0  # s without a first sense before an agent says it hears no plant
POLL = 0.05  # s: a waiting plant looks at the clock at least this often
#: s: a node's main thread looks at its core's timer, the subscribers the core waits to know of and the stop flag
#: at least this often (node.runtime; the plant core's own look at the clock is POLL)
NODE_SLICE = 0.05
SELF_PAUSE = 0.5  # s: a poll that came this much late means the plant itself was paused, not its agents
START_REPORT_EVERY = 5.0  # s between the plant's "waiting ... for" lines while it starts
PLANT_PROGRESS_EVERY = 5.0  # s between the plant's progress lines (tick, sim time, |E| to the last waypoint)
#: late ticks, late wakes and the cycle collector's pauses a process keeps for its closing figures (the first so
#: many; the counts go on past it): what made each deadline miss (docs/design.md, "The cycle collector")
LATE_NOTED = 1000
#: chains of at least this many segments take the component-major path of the numpy kernels (plant.kinematics,
#: segment_agent.law): each component one contiguous run over the chain, in the same operations and order (the
#: same bits)
COMPONENT_MIN = 128
ROWS_MAX = 24  # Euler on chains up to this many segments (lockstep, and all realtime) on float rows (plant.rows)
#: zenoh's runtimes in a node's process: all handed over to one worker thread, which wakes fewer threads per
#: message (docs/bench_loop.md); a ZENOH_RUNTIME in the environment is taken instead (``()``: zenoh's own)
ZENOH_RUNTIME = (
    "(app: (worker_threads: 1), tx: (handover: app), rx: (handover: app), acc: (handover: app), net: (handover: app))"
)
#: how ``concord up``'s peers on one machine reach each other: ``tcp``, or ``unix`` sockets (a few
#: percent faster, but a stopped process fills its peers' small socket buffers within seconds: docs/bench_loop.md;
#: docs/design.md, "Links")
LINK = "tcp"
LINKS = ("tcp", "unix")
ZENOH_OWN_RUNTIME = "()"  # zenoh's own runtimes (its tx, rx and other runtimes apart)
#: the router's: zenoh's own layout; on one thread the hub of 64 processes let their leases lapse at the start of a
#: run
ROUTER_ZENOH_RUNTIME = ZENOH_OWN_RUNTIME
ROUTER_PORT = 7447  # a zenoh router's port: zenoh's own default, the router process's and concord creds' lines
ROUTER_LISTEN = f"tcp/0.0.0.0:{ROUTER_PORT}"  # the router process's endpoint when given none
LOOPBACK_LISTEN = "tcp/127.0.0.1:0"  # a peer of a bus on this machine listens here (any free port), not on all
#: room for a burst in every link's queue of data messages (zenoh's default: 2 batches; an express message
#: takes a batch of its own, and the plant puts N + 1 of them at once): a realtime run's messages, which
#: drop when no batch is free for 1 ms, are not lost on a link whose send thread wakes late (docs/design.md,
#: "Congestion").  Batches are allocated only when used.
TX_QUEUE = {"transport/link/tx/queue/size/data": 16}
FLUSH_INTERVAL = 0.1  # s: the recorder closes its open MCAP chunk at least this often (a killed one loses it)
CHUNK_SIZE = 128 * 1024  # bytes: the recorder's MCAP chunk closes when it grows beyond this, uncompressed
COMPRESSION = "zstd"  # the recorder's MCAP chunks (zstd, lz4 or none)
COMPRESSIONS = ("zstd", "lz4", "none")
SCENE_EVERY = 10  # ticks: the recorder writes a foxglove.SceneUpdate on /scene every k-th tick
RERUN_EVERY = 1  # ticks: the recorder draws the arcs in Rerun every k-th tick
PROGRESS_EVERY = 5.0  # s between concord up's progress lines when its output is no terminal, and concord sim's
HELD_WINDOW = 10.0  # s: a segment the plant held still this recently is named on concord up's progress line
PROGRESS_BAR = 20  # characters of concord up's bar on a terminal (the line after it is cut at the width)

# ------------------------------------------------------------------ the processes' start and stop

NODE_STOP_GRACE = 30.0  # s: after a stop signal, the kernel ends a node process whose shutdown hangs this long
#: s: the recorder's backstop after SIGTERM, room to finish a long MCAP (the launcher waits LAUNCH_RECORDER_GRACE)
RECORDER_STOP_GRACE = 120.0
RECORDER_SETTLE = 0.1  # s of silence the recorder awaits after SIGTERM before its session closes ...
RECORDER_MAX_SETTLE = 1.0  # ... for at most this long
#: s: the recorder's undeclare of its subscriptions; a stuck one once cost a run its MCAP summary. Short:
#: docker-compose down stops the router beside the recorder and gives each container 5 s before SIGKILL, and
#: settling takes up to RECORDER_MAX_SETTLE before it
RECORDER_UNDECLARE_TIMEOUT = 1.0
VIEW_INTERVAL = 0.1  # s between the recorder's live Rerun batches
RERUN_CLOSE_TIMEOUT = 10.0  # s a Rerun stream may take to deliver its last batch and close
LAUNCH_STOP_GRACE = 10.0  # s concord up gives each process after SIGTERM before SIGKILL ...
LAUNCH_RECORDER_GRACE = 60.0  # ... and the recorder, which finishes its MCAP
#: s concord up waits for the router or the plant to listen, for the recorder to subscribe, or (after the run)
#: for it to say where it serves Rerun
LAUNCH_WAIT = 30.0
LAUNCH_URL_WAIT = 5.0  # s concord up waits for the served URL while the run goes on (the recorder is up already)
LAUNCH_MATCH_WAIT = 5.0  # s concord up's config and fault events wait for the recorder's subscription to match
THREAD_JOIN_WAIT = 5.0  # s a stop waits for its helper thread (the fault injector's, a delay's sender) to end
CONFIG_LINK_WAIT = 10.0  # s concord up's config session waits for its link into the mesh
CONFIG_SETTLE = 0.1  # s after that link opens, for the declarations sent as it opened
#: s: a stop signal this soon after the first is the same stop (``timeout -s INT`` signals concord up, then its
#: process group); a later one kills what is still closing
SAME_STOP_S = 0.5
HOOK_WAIT = 10.0  # s a process (just restarted) may take to install its delay hook (a fault run's delay)

# ------------------------------------------------------------------ exit codes

EXIT_OK = 0  # converged
EXIT_NOT_CONVERGED = 1
EXIT_BAD_INPUT = 2
EXIT_RUN_FAILED = 3  # the run, a child or an output failed
EXIT_SIGNAL = 128  # + the signal that stopped it
EXIT_BROKEN_PIPE = EXIT_SIGNAL + 13  # the reader of stdout left early, as for a process that SIGPIPE ends


def param_problem(name: str, value: Any) -> str | None:
    """What is wrong with run parameter ``name`` = ``value`` on its own (None: nothing); the reason only.

    The one rule per parameter that a scenario (``concord.config``) and a process's flags both apply.
    """
    param = RUN_PARAMS[name]
    if param.choices:
        return None if value in param.choices else f"must be one of {', '.join(param.choices)}"
    if name == "segments":
        if isinstance(value, bool) or not isinstance(value, int):
            return "expected an integer"
        return None if 1 <= value <= MAX_SEGMENTS else f"must be between 1 and {MAX_SEGMENTS}"
    if name == "rt_priority":
        if isinstance(value, bool) or not isinstance(value, int):
            return "expected an integer"
        return None if 0 <= value <= MAX_RT_PRIORITY else f"must be between 0 and {MAX_RT_PRIORITY}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return "expected a number"
    try:
        x = float(value)
    except OverflowError:  # an integer too large for a float
        x = math.inf
    if not math.isfinite(x):
        return "must be a finite number"
    if name == "init_bend":
        return None if abs(x) < 2 * math.pi else "must lie in (-2 pi, 2 pi)"
    upper = _UPPER.get(name)
    if x <= 0:
        return "must be a finite number > 0"
    if upper is not None and x > upper:
        return f"must be <= {upper:g}"
    return None


MAX_START_TIMEOUT = 86_400.0  # s: a plant waits at most a day for its agents (started by hand, say)
MAX_CMD_TIMEOUT = 3600.0  # s: lockstep, the longest a round may wait for a silent agent
MAX_STALE = 3600.0  # s: realtime, the oldest command that still counts
MAX_CLAIM_HOLD = 3600.0  # s: the longest a claimed slot stays reserved without its token

#: run parameters with an upper bound (the rest need only be finite and > 0); a timeout beyond its bound
#: would overflow a wait (``threading.Event.wait(1e300)`` raises) or hold a run for ever
_UPPER = {"segment_length": MAX_SEGMENT_LENGTH, "gain": MAX_GAIN, "shape_gain": MAX_SHAPE_GAIN, "dt": MAX_DT,
          "rate": MAX_RATE,
          "time_scale": MAX_TIME_SCALE, "start_timeout": MAX_START_TIMEOUT, "cmd_timeout": MAX_CMD_TIMEOUT,
          "stale": MAX_STALE, "claim_hold": MAX_CLAIM_HOLD}


def run_length_problem(duration: float, step: float) -> str | None:
    """Why ``duration`` s of ticks ``step`` s long (both valid on their own) is no run, or None: more than
    ``MAX_TICKS`` steps, or none.  The one rule a scenario (``concord.config``) and the plant's flags both apply."""
    steps = duration / step
    if not math.isfinite(steps) or steps > MAX_TICKS + 1:  # before round() makes an int of it
        return f"{duration:g} s at dt={step:g} s exceeds the limit of {MAX_TICKS} steps"
    ticks = round(steps)
    if ticks < 1:
        return f"shorter than one step dt={step}"
    if ticks > MAX_TICKS:
        return f"{ticks} steps exceeds the limit of {MAX_TICKS}"
    return None


def realtime_step_problem(rate: float, time_scale: float) -> str | None:
    """Why a realtime run's step, ``time_scale / rate`` simulated s a period, is too long (beyond ``MAX_DT``), or
    None; the one rule a scenario and the plant's flags both apply."""
    step = time_scale / rate
    if step <= MAX_DT:
        return None
    return (f"time_scale / rate is the realtime step, at most {MAX_DT:g} s; rate {rate:g} Hz with time_scale "
            f"{time_scale:g} gives {step:g} s")


def path_laplacian_lambda_max(n: int) -> float:
    """The largest eigenvalue of the n-node path Laplacian, ``2 + 2 cos(pi / n)`` (0 for one segment)."""
    return 2.0 + 2.0 * math.cos(math.pi / n) if n > 1 else 0.0


def periods_in(seconds: float, rate: float) -> int:
    """The whole periods of ``rate`` Hz that ``seconds`` takes, rounded up; a product a rounding error puts just
    above a whole number (0.07 s at 100 Hz: 7.000000000000001) is that number."""
    periods = seconds * rate
    return math.ceil(periods - 1e-9 * max(1.0, periods))


def realtime_stale(stale: float, rate: float) -> float:
    """The realtime staleness limit: ``stale`` s, but never under ``STALE_PERIODS`` periods.

    A command is held a whole period before the next one comes, so a limit under
    one period would hold every segment still at low rates (1 Hz with the 0.1 s default).
    """
    return max(stale, STALE_PERIODS / rate)
