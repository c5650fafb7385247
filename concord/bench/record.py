"""``concord bench record``: can the recorder keep up, and how fast is replay?

* **Recorder throughput.**  A separate publisher process sends the traffic of a
  lockstep run of N = 15 segments (per tick: ``tip``, N ``sense``, N ``state``,
  ``term``, N ``cmd``; real payloads from :mod:`bus_config.wire.codec`) at a given
  tick rate, over real Zenoh on loopback, to a ``python -m recorder`` process.
  Published and recorded counts are compared per run; the sustained rate is the
  highest one with zero loss.  The rates tried are multiples of the fastest
  lockstep run at N = 15 (measured with ``concord up --no-record`` unless
  ``quick``; then the 330 ticks/s a crude prototype reached), and "as fast as the
  publisher can".
* **Bytes per message** of the MCAP files (zstd chunks, with the ``/scene`` channel).
* **Replay speed**: MCAP messages per second into an ``.rrd`` file (``concord replay``), on a
  recorded simulation of N = 15 for 6 000 ticks (282 k messages; 2 000 ticks with ``quick``).

``python -m concord.bench.record publish ...`` is the publisher process.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bus_config.defaults import EXIT_BAD_INPUT
from bus_config.node.args import ProcessArgumentParser
from bus_config.node.proc import exit_process

LOCKSTEP_N15_FALLBACK = 330.0  # ticks/s, a crude prototype's figure, when not measured
SEGMENTS = 15
REPLAY_TARGET = 100_000.0  # messages/s
KEPT_UP_LAG_S = 1.0  # a trial kept up: the recorder no further behind than this at its worst ...
KEPT_UP_DRAIN_S = 2.0  # ... and its queue drained within this once the publisher stopped


# =============================================================================== publisher process


def _round_payloads(n: int, ticks: int) -> list[list[tuple[int, bytes]]]:
    """Per tick, ``(key slot, payload)`` in the order a lockstep round sends them."""
    from bus_config.wire import codec
    from plant.kinematics import initial_state, relative_rotations, tip_position

    p, R = initial_state(n, 1.0, 0.3)
    rel = relative_rotations(R)
    tip = tip_position(p, R)
    rng = np.random.default_rng(1)
    out = []
    for k in range(ticks):
        t = k * 0.01
        jitter = 1e-3 * rng.standard_normal((n, 3))
        pk = p + jitter
        rnd: list[tuple[int, bytes]] = [(0, codec.encode_tip(k, 0, t, tip, R[-1], n, n))]
        rnd += [(i, codec.encode_sense(k, 0, i, t, pk[i - 1], rel[i - 1], i > 1, i < n, i == n))
                for i in range(1, n + 1)]
        rnd += [(n + i, codec.encode_state(k, 0, i, pk[i - 1], rel[i - 1])) for i in range(1, n + 1)]
        rnd.append((3 * n + 1, codec.encode_term(k, 0, n, jitter[-1], 0, 1.0)))
        rnd += [(2 * n + i, codec.encode_cmd(k, 0, i, jitter[i - 1], jitter[i - 1])) for i in range(1, n + 1)]
        out.append(rnd)
    return out


def publish_main(argv: list[str] | None = None) -> int:
    """The publisher: lockstep-shaped traffic at ``--rate`` ticks/s (0: flat out); STATS on stderr."""
    from bus_config.node.proc import emit_stats
    from bus_config.transport.bus import Bus

    ap = ProcessArgumentParser(prog="python -m concord.bench.record publish")
    ap.add_argument("--connect", required=True)
    ap.add_argument("--robot", default="bench")
    ap.add_argument("--segments", type=int, default=SEGMENTS)
    ap.add_argument("--ticks", type=int, default=1000)
    ap.add_argument("--rate", type=float, default=0.0, help="ticks/s; 0 = as fast as possible")
    args = ap.parse_args(argv)
    n = args.segments
    rounds = _round_payloads(n, args.ticks)
    bus = Bus.open("peer", listen=[], connect=[args.connect], robot=args.robot, name="bench-publisher")
    try:
        k = bus.keys
        # slots: 0 tip, 1..n sense, n+1..2n state, 2n+1..3n cmd, 3n+1 term
        seg = range(1, n + 1)
        keys = [k.tip(), *(k.sense(i) for i in seg), *(k.state(i) for i in seg), *(k.cmd(i) for i in seg), k.term()]
        pubs = [bus.publisher(key, express=True) for key in keys]
        seen = []
        bus.watch_liveliness(k.recorder_alive(), lambda _k, a: seen.append(a))
        deadline = time.monotonic() + 30
        while not (seen and all(p.wait_matching(0.0) for p in pubs)) and time.monotonic() < deadline:
            time.sleep(0.01)
        period = 1.0 / args.rate if args.rate > 0 else 0.0
        sent = 0
        t0 = time.perf_counter()
        next_t = t0
        for rnd in rounds:
            for slot, payload in rnd:
                pubs[slot](payload)
            sent += len(rnd)
            if period:
                next_t += period
                wait = next_t - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
        seconds = time.perf_counter() - t0
        time.sleep(2.0)  # a put returns once queued: let zenoh deliver the queue before the session closes
    finally:
        bus.close()
    emit_stats({"process": "bench-publisher", "published": sent, "seconds": seconds, "ticks": args.ticks,
                "messages_per_s": sent / seconds if seconds > 0 else None})
    return 0


# =============================================================================== orchestration


def _python() -> list[str]:
    return [sys.executable]


def missing_rounds(seen: dict[str, set[tuple[int, int]]], want: dict[str, int]) -> int:
    """How many of each topic's rounds ``(tick, 0)`` of ticks ``0 .. want[topic] - 1`` are not in ``seen`` (the
    recording's rounds by topic): a run's extra rounds (the final sense's, a resent term's) are no offset for a
    lost one."""
    return sum(len({(k, 0) for k in range(n)} - seen.get(topic, set())) for topic, n in want.items())


def _lockstep_run(record: bool, duration: float = 5.0) -> dict[str, Any] | None:
    """A real ``concord up`` lockstep run at N = 15; with ``record``, its MCAP checked for losses."""
    from bus_config.wire.keys import Keys
    from recorder.mcap_read import McapFile
    from recorder.messages import parse

    with tempfile.TemporaryDirectory() as tmp:
        flags = [] if record else ["--no-record"]
        proc = subprocess.run(
            [*_python(), "-m", "concord", "up", "--segments", str(SEGMENTS), "--duration", repr(duration), *flags,
             "--run-dir", tmp, "--json"], capture_output=True, text=True, timeout=900)
        try:
            summary = json.loads(proc.stdout.strip().splitlines()[-1])
        except (ValueError, IndexError):
            return None
        out: dict[str, Any] = {"ticks": summary["ticks"], "ticks_per_s": summary["ticks_per_s"],
                               "wall_time": summary["wall_time"]}
        if record:
            T = summary["ticks"]
            rounds: dict[str, set[tuple[int, int]]] = {}
            with McapFile(summary["mcap"]) as f:
                for ch, _l, _p, _s, data in f.messages(("sense", "state", "cmd", "tip", "term")):
                    assert ch.kind is not None  # messages(kinds) yields only channels of those kinds
                    m = parse(ch.kind, data)
                    rounds.setdefault(ch.topic, set()).add((m.tick, m.stage))
            keys = Keys()  # concord up's robot
            want = {keys.of(k, i): T for i in range(1, SEGMENTS + 1) for k in ("sense", "state", "cmd")}
            want.update({keys.tip(): T + 1, keys.term(): T + 1})
            missing = missing_rounds(rounds, want)
            out.update(expected_rounds=sum(want.values()), missing_rounds=missing,
                       recorder=summary.get("recorder"), bytes=Path(summary["mcap"]).stat().st_size)
        return out


def _lockstep_rate(quick: bool) -> tuple[float, str, dict[str, Any] | None, dict[str, Any] | None]:
    """Ticks/s of the fastest lockstep run at N = 15 (no recorder), and the same run recorded."""
    if quick:
        return LOCKSTEP_N15_FALLBACK, "a crude prototype's figure (quick)", None, None
    bare = _lockstep_run(False)
    recorded = _lockstep_run(True)
    if bare is None:
        return LOCKSTEP_N15_FALLBACK, "a crude prototype's figure (measurement failed)", None, recorded
    return float(bare["ticks_per_s"]), "measured: concord up --segments 15 --no-record", bare, recorded


def _trial(tmp: Path, name: str, ticks: int, rate: float) -> dict[str, Any]:
    """One recorder run against one publisher run."""
    from bus_config.node.proc import parse_stats
    from bus_config.transport.session import free_port
    from bus_config.wire.keys import PREFIX
    from recorder.mcap_read import McapFile

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = tmp / f"{name}.mcap"
    rec_log = tmp / f"{name}.recorder.log"
    with open(rec_log, "wb") as log:
        rec = subprocess.Popen([*_python(), "-m", "recorder", "--out", str(out), "--robot", "bench", "--listen", ep],
                               stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        pub = subprocess.run([*_python(), "-m", "concord.bench.record", "publish", "--connect", ep, "--segments",
                              str(SEGMENTS), "--ticks", str(ticks), "--rate", repr(rate)],
                             capture_output=True, text=True, timeout=600)
        t_end = time.monotonic()
        rec.send_signal(signal.SIGTERM)
        rec.wait(timeout=120)
        drain = time.monotonic() - t_end
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.wait()
    pstats = parse_stats(pub.stderr) or {}
    rstats = parse_stats(rec_log.read_text(errors="replace")) or {}
    with McapFile(out) as f:
        counts = f.counts()
        complete = f.complete
    recorded = sum(c for topic, c in counts.items() if topic.startswith(f"{PREFIX}/"))
    published = int(pstats.get("published", 0))
    messages = sum(counts.values())
    sent_per_s = pstats.get("messages_per_s") or 0.0
    lag = (rstats.get("max_backlog") or 0) / sent_per_s if sent_per_s else None
    return {
        "name": name, "target_ticks_per_s": rate or None, "ticks": ticks, "published": published,
        "recorded": recorded, "lost": published - recorded, "complete_file": complete,
        "publish_seconds": pstats.get("seconds"), "messages_per_s": pstats.get("messages_per_s"),
        "ticks_per_s": ticks / pstats["seconds"] if pstats.get("seconds") else None,
        "recorder_max_backlog": rstats.get("max_backlog"), "recorder_drain_s": drain,
        "recorder_max_lag_s": lag,
        "kept_up": bool(lag is not None and lag <= KEPT_UP_LAG_S and drain <= KEPT_UP_DRAIN_S),
        "recorder_cpu_s": rstats.get("cpu_s"),
        "malformed": rstats.get("malformed"),
        "bytes": out.stat().st_size, "bytes_per_message": out.stat().st_size / messages if messages else None,
        "mcap": str(out), "mcap_messages": messages,
    }


def bench_record(quick: bool = False, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the trials and the replay measurement; a JSON-ready dict.  ``progress``: a line as each part begins."""
    say = progress or (lambda _line: None)
    say("the lockstep runs at N = 15 (one recorded), for the rate to record at")
    lockstep, source, bare, recorded_run = _lockstep_rate(quick)
    seconds = 3.0 if quick else 8.0
    factors = (1.0, 4.0) if quick else (1.0, 2.0, 4.0)
    trials = []
    with tempfile.TemporaryDirectory(prefix="concord-bench-record-") as tmp_name:
        tmp = Path(tmp_name)
        for f in factors:
            rate = lockstep * f
            say(f"trial x{f:g}: the recorder beside a publisher at {rate:.0f} ticks/s for {seconds:g} s")
            trials.append(_trial(tmp, f"x{f:g}", max(50, int(rate * seconds)), rate))
        say("trial flat_out: the publisher as fast as it can")
        trials.append(_trial(tmp, "flat_out", int(lockstep * 4 * seconds), 0.0))
        say("the replay of a recorded run into a Rerun file")
        replay = _replay_speed(_replay_input(tmp / "replay.mcap", 2000 if quick else 6000), tmp / "replay.rrd")
    ok = [t for t in trials if t["lost"] == 0 and t["published"] > 0 and t["kept_up"]]
    best = max(ok, key=lambda t: t["messages_per_s"] or 0.0) if ok else None
    lockstep_msgs = lockstep * (3 * SEGMENTS + 2)
    for t in trials:
        t.pop("mcap", None)
    return {
        "benchmark": "record",
        "quick": quick,
        "segments": SEGMENTS,
        "messages_per_tick": 3 * SEGMENTS + 2,
        "lockstep_ticks_per_s": lockstep,
        "lockstep_source": source,
        "lockstep_messages_per_s": lockstep_msgs,
        "lockstep_run": bare,
        "lockstep_run_recorded": recorded_run,
        "trials": trials,
        "sustained_messages_per_s": best["messages_per_s"] if best else 0.0,
        "sustained_ticks_per_s": best["ticks_per_s"] if best else 0.0,
        "bytes_per_message": float(np.mean([t["bytes_per_message"] for t in trials if t["bytes_per_message"]])),
        "replay": replay,
        "targets": {
            "keeps_up_with_lockstep_n15": bool(trials[0]["lost"] == 0 and best is not None
                                               and (best["messages_per_s"] or 0) >= 0.95 * lockstep_msgs
                                               and (recorded_run is None or recorded_run["missing_rounds"] == 0)),
            "replay_100k_messages_per_s": bool((replay.get("messages_per_s") or 0) >= REPLAY_TARGET),
        },
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
    }


def _replay_input(path: Path, ticks: int) -> Path:
    """A long N = 15 run to replay: ``concord sim --record`` of ``ticks`` ticks (47 messages each, plus /scene)."""
    from concord.config import make_config
    from concord.sim.loopback import LoopbackRun

    cfg = make_config(None, {"segments": SEGMENTS, "duration": ticks * 0.01, "target": [-4.0, 9.0, 1.0]})
    LoopbackRun(cfg, cfg.waypoints(None), record=path).run()
    return path


def _replay_speed(mcap: Path, rrd: Path) -> dict[str, Any]:
    try:
        from recorder.replay import replay
    except ImportError as exc:  # rerun-sdk is optional
        return {"error": f"rerun-sdk missing: {exc}"}
    cpu0 = time.process_time()
    stats = replay(mcap, f"save:{rrd}")
    cpu = time.process_time() - cpu0
    stats["cpu_seconds"] = cpu
    stats["messages_per_cpu_s"] = stats["messages"] / cpu if cpu > 0 else None
    stats["rrd_bytes"] = rrd.stat().st_size
    stats.pop("target", None)
    return stats


def format_bench_record(result: dict[str, Any]) -> str:
    """A short table of :func:`bench_record`'s result."""
    lines = [f"lockstep N={result['segments']}: {result['lockstep_ticks_per_s']:.0f} ticks/s "
             f"= {result['lockstep_messages_per_s']:.0f} messages/s ({result['lockstep_source']})",
             f"{'trial':>9} {'ticks/s':>9} {'msgs/s':>9} {'published':>10} {'recorded':>9} {'lost':>5} "
             f"{'lag s':>6} {'drain s':>7} {'kept up':>7} {'B/msg':>6}"]
    for t in result["trials"]:
        lines.append(f"{t['name']:>9} {t['ticks_per_s'] or 0:9.0f} {t['messages_per_s'] or 0:9.0f} "
                     f"{t['published']:10d} {t['recorded']:9d} {t['lost']:5d} {t['recorder_max_lag_s'] or 0:6.2f} "
                     f"{t['recorder_drain_s'] or 0:7.2f} {'yes' if t['kept_up'] else 'no':>7} "
                     f"{t['bytes_per_message'] or 0:6.1f}")
    r = result["replay"]
    if "messages_per_s" in r:
        lines.append(f"replay: {r['messages']} messages in {r['seconds']:.2f} s = {r['messages_per_s']:.0f} msgs/s "
                     f"(per CPU s: {r['messages_per_cpu_s'] or 0:.0f})")
    for name in ("lockstep_run", "lockstep_run_recorded"):
        run = result.get(name)
        if run:
            extra = f", {run['missing_rounds']} of {run['expected_rounds']} rounds missing in the MCAP" \
                if "missing_rounds" in run else ""
            lines.append(f"{name}: {run['ticks']} ticks at {run['ticks_per_s']:.0f} ticks/s{extra}")
    lines.append(f"sustained (no loss, kept up: lag <= {KEPT_UP_LAG_S:g} s and drain <= {KEPT_UP_DRAIN_S:g} s): "
                 f"{result['sustained_messages_per_s']:.0f} messages/s; targets: "
                 + ", ".join(f"{name.replace('_', ' ')} {'met' if met else 'MISSED'}"
                             for name, met in result["targets"].items()))
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "publish":
        exit_process(publish_main(sys.argv[2:]))
    print("usage: python -m concord.bench.record publish --connect EP [--rate TICKS_PER_S]", file=sys.stderr)
    sys.exit(EXIT_BAD_INPUT)
