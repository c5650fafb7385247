"""``python -m segment_agent``: one segment's agent, :class:`segment_agent.core.AgentCore` on a zenoh bus.

Flags, the bus, an optional slot claim (``--index auto``), then the core runs
until a stop signal.  The protocol itself is in ``segment_agent/core.py``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from bus_config import defaults as D
from bus_config.node.args import ProcessArgumentParser
from bus_config.node.logs import setup_logging
from bus_config.node.proc import StopFlag, emit_stats
from bus_config.node.runtime import NodeRuntime
from bus_config.transport.bus import Bus
from bus_config.transport.claim import claim_slot, claimer_id
from bus_config.transport.delay import install_delay_hook
from bus_config.transport.session import add_bus_arguments, profile_logs_in, profile_user
from segment_agent.core import AgentCore, run_realise, run_shape_gain


def _index_arg(text: str) -> int | str:
    if text.strip().lower() == "auto":
        return "auto"
    try:
        index = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 1 or 'auto', got {text!r}") from None
    if not 1 <= index <= D.MAX_SEGMENTS:
        raise argparse.ArgumentTypeError(f"must be between 1 and {D.MAX_SEGMENTS} (or 'auto'), got {text.strip()[:20]}")
    return index


def build_parser() -> ProcessArgumentParser:
    parser = ProcessArgumentParser(prog="python -m segment_agent", description=__doc__.splitlines()[0],
                                   name="segment_agent")
    env = parser.env
    parser.add_argument(
        "--index", type=_index_arg, default=env("--index", "SEGMENT_INDEX"),
        help="this segment's index i (1..N, base to tip), or 'auto' to claim a free slot from the plant "
             "(env SEGMENT_INDEX)",
    )
    parser.add_argument("--claim-timeout", type=float, default=env("--claim-timeout", "CONCORD_CLAIM_TIMEOUT", "0"),
                        help="--index auto: give up after this many s without a slot (0: keep asking; "
                             "env CONCORD_CLAIM_TIMEOUT)")
    mode = D.RUN_PARAMS["mode"]
    parser.add_argument("--mode", choices=mode.choices, default=env("--mode", mode.env, mode.default),
                        help=f"the timing mode to expect (env {mode.env}); the agent follows the mode the plant's "
                             "senses carry, and logs a change")
    parser.add_params("shape", "shape_gain")
    parser.add_argument("--free-base", action="store_true", default=os.environ.get(D.ENV_BASE) == "free",
                        help="shape continuity: the base is not clamped (segment 1's frame may turn; "
                             f"env {D.ENV_BASE})")
    parser.add_argument("--plant", choices=D.PLANTS, default=env("--plant", D.ENV_PLANT, D.PLANT),
                        help="the plant the commands drive: kinematic (the paper's, three rates per segment) or pcc "
                             "(a PCC arc's two rates, the law realised through them); the agent follows the kind "
                             f"the plant's senses carry, and logs a change (env {D.ENV_PLANT})")
    parser.add_argument("--realise", choices=D.REALISATIONS, default=env("--realise", D.ENV_REALISE, D.REALISE),
                        help="on a PCC plant whose senses do not say the run's realisation (they do: the agent "
                             "follows the plant's --realise, and logs a change): the frame rate relayed from the "
                             "upstream neighbour within the tick "
                             "(exact), one tick late (late), or ignored (naive: it does not converge); "
                             f"env {D.ENV_REALISE}")
    parser.add_argument("--end", action="store_true",
                        help="this is the end segment of the robot (it listens for no segment after it, and to the "
                             "leader's term from the start); a launcher that knows N says so")
    add_bus_arguments(parser)
    return parser


def _refused(args: argparse.Namespace, parser: ProcessArgumentParser) -> str | None:
    """What is wrong with the flags, as one line; None when they are fine."""
    if args.index is None:
        return "--index: required (a number >= 1 or 'auto'; env SEGMENT_INDEX)"
    problem = parser.check_params(args, "shape", "shape_gain")
    if problem:
        return problem
    if not (args.claim_timeout >= 0 and args.claim_timeout != float("inf")):
        return f"{parser.origin('--claim-timeout')}: must be a finite number >= 0"
    if args.index == "auto":
        if profile_logs_in(args.profile):
            return "--index auto: on a secure bus an agent's credentials fix its index; give --index N"
        return None
    user = profile_user(args.profile)
    if user is not None and user.startswith("seg") and user != f"seg{args.index}":
        return (f"--index {args.index}: the profile logs in as {user}, whom the bus grants only segment "
                f"{user[3:]}'s keys; give --index {user[3:]} or that segment's profile")
    return None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    problem = _refused(args, parser)
    if problem:
        print(f"segment_agent: error: {problem}", file=sys.stderr)
        return D.EXIT_BAD_INPUT
    auto = args.index == "auto"
    log = setup_logging("seg?" if auto else f"seg{args.index}")
    stop = StopFlag()
    try:
        bus = Bus.from_args(args, name="seg" if auto else f"seg{args.index}")
    except ValueError as exc:
        print(f"segment_agent: error: {exc}", file=sys.stderr)
        return D.EXIT_BAD_INPUT
    end = args.end
    claim: dict[str, object] = {}  # the slot claim's figures, for STATS
    if auto:
        claimer = claimer_id()
        log.info("claiming a slot as %s", claimer)
        slot = None
        try:
            slot = claim_slot(bus, claimer, stop=stop, timeout=args.claim_timeout, log=log, figures=claim)
        finally:
            if slot is None:
                bus.close()
        if slot is None:  # claim_slot said why
            emit_stats({"claim": claim})
            return D.EXIT_OK if stop else D.EXIT_RUN_FAILED
        args.index, end = slot.index, slot.is_end
        bus.name = f"seg{slot.index}"
        log = setup_logging(f"seg{slot.index}")
        log.info("claimed slot %d%s as %s", slot.index, " (the end segment)" if slot.is_end else "", claimer)
    core = AgentCore(args.index, args.mode, robot=bus.robot, end=end, pid=os.getpid(), log=log,
                     shape_gain=run_shape_gain(args.shape, args.shape_gain), clamped_base=not args.free_base,
                     realise=run_realise(args.plant, args.realise), pcc_realise=args.realise)
    runtime = NodeRuntime(bus, core, log)
    install_delay_hook(runtime, f"seg{args.index}", log)
    t0 = time.monotonic()
    try:
        runtime.call("start")
        log.info("up: subscribed %s", ", ".join(bus.declared_subscriptions))
        runtime.run(stop, started=True)
    finally:
        if core.term_subscribed:
            log.info("subscribed %s", ", ".join(bus.declared_subscriptions))
        core.rejects.flush()
        emit_stats({**core.stats(), "superseded": bus.superseded, **runtime.gc.figures(),
                    **({"claim": claim} if auto else {}),
                    "numpy_loaded": "numpy" in sys.modules,  # never: ~15 MB of RSS
                    "wall": time.monotonic() - t0})
        bus.close()
    return D.EXIT_OK
