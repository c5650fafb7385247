"""Ways of moving a message that the benchmarks compare: the thread that delivers it, zenoh's runtimes,
the thread that writes it, where the plant waits for its commands, and the link between the processes
(docs/bench_loop.md).

A :class:`Variant` reaches a benchmark's child processes through their environment
(:data:`SWITCHES`) and, for the link,
through the endpoints each benchmark gives them (:attr:`Variant.link`), so the same variant runs the bare
loop, the bus floor and concord itself.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

from bus_config import defaults as D
from bus_config.transport.bus import DEFAULT_DELIVERY, DELIVERIES, ENV_DELIVERY
from bus_config.transport.session import ENV_LOWLATENCY, ENV_QOS

#: how the bare plant waits for a tick's commands: on its command channel itself (one hop from zenoh's thread, as
#: concord's plant, whose core runs on its subscription's thread), or woken by a Condition that its subscription's
#: own Python thread sets (a hop more: the bare loop's default before; docs/bench_loop.md)
PLANT_WAITS = ("channel", "condition")
DEFAULT_PLANT_WAIT = "channel"
ENV_PLANT_WAIT = "CONCORD_PLANT_WAIT"
#: the environment variables a variant sets (every other one it leaves as it is)
SWITCHES = ("ZENOH_RUNTIME", ENV_DELIVERY, ENV_LOWLATENCY, ENV_QOS, ENV_PLANT_WAIT)


@dataclass(frozen=True)
class Variant:
    """One way of moving messages, as environment settings for every process of a run."""

    name: str
    delivery: str = DEFAULT_DELIVERY  # bus_config.transport.bus.DELIVERIES
    runtime: str | None = None  # a ZENOH_RUNTIME value; None: concord's (bus_config.defaults.ZENOH_RUNTIME)
    lowlatency: bool = False  # transport/unicast/lowlatency (puts written on the calling thread)
    qos: bool = True  # zenoh's QoS (lowlatency turns it off in any case)
    plant_wait: str = DEFAULT_PLANT_WAIT  # the bare plant: its own channel, or a Condition set by the pump
    link: str = D.LINK  # tcp, or unix sockets (bus_config.defaults.LINKS)
    about: str = ""

    def __post_init__(self) -> None:
        if self.delivery not in DELIVERIES:
            raise ValueError(f"variant {self.name}: unknown delivery {self.delivery!r}")
        if self.plant_wait not in PLANT_WAITS:
            raise ValueError(f"variant {self.name}: unknown plant wait {self.plant_wait!r}")
        if self.link not in D.LINKS:
            raise ValueError(f"variant {self.name}: unknown link {self.link!r}")

    @property
    def settings(self) -> tuple:
        """How it moves messages, its name and words aside: two variants alike in these are one."""
        runtime = D.ZENOH_RUNTIME if self.runtime is None else self.runtime  # what the processes end up on
        return self.delivery, runtime, self.lowlatency, self.qos and not self.lowlatency, self.plant_wait, self.link

    def env(self, base: dict[str, str] | None = None) -> dict[str, str]:
        """``base`` (default: this process's environment) with this variant's settings and no others."""
        env = dict(os.environ if base is None else base)
        for var in (*SWITCHES, "CONCORD_LISTEN", "CONCORD_CONNECT"):  # endpoints: each benchmark gives its own
            env.pop(var, None)
        if self.runtime is not None:
            env["ZENOH_RUNTIME"] = self.runtime
        if self.delivery != DEFAULT_DELIVERY:
            env[ENV_DELIVERY] = self.delivery
        if self.lowlatency:
            env[ENV_LOWLATENCY] = "1"
        if not self.qos:
            env[ENV_QOS] = "0"
        if self.plant_wait != DEFAULT_PLANT_WAIT:
            env[ENV_PLANT_WAIT] = self.plant_wait
        return env


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("default", about="pumped subscriptions (a Python thread per subscription), zenoh on one thread, "
                              f"{D.LINK} links, the bare plant on its own command channel"),
    Variant("zenoh", runtime=D.ZENOH_OWN_RUNTIME, plant_wait="condition",
            about="the default when the loop's goals were set: zenoh's own runtimes (tx, rx and the others apart), "
                  "the bare plant woken by a Condition"),
    Variant("condition", plant_wait="condition",
            about="the bare plant's main thread woken by a Condition its subscription's thread sets"),
    Variant("tcp", link="tcp", about="zenoh on one thread, every link tcp"),
    Variant("unix", link="unix", about="zenoh on one thread, every link a unix socket (each process listens on one)"),
    Variant("callback", delivery="callback", about="zenoh-python's callback thread fed by a queue"),
    Variant("direct", delivery="direct", about="callbacks run on zenoh's receive thread (no hand-off)"),
    Variant("rx1", runtime="(rx: (worker_threads: 1))", about="zenoh's receive runtime on one worker thread"),
    Variant("rx1-tx1", runtime="(rx: (worker_threads: 1), tx: (worker_threads: 1))",
            about="receive and transmit runtimes on one worker thread each, kept apart"),
    Variant("single", runtime=D.ZENOH_RUNTIME, about="every zenoh runtime handed over to one thread (named)"),
    Variant("lowlatency", lowlatency=True, about="lowlatency transport, QoS off: a put is written by its caller"),
    Variant("noqos", qos=False, about="zenoh's QoS off alone: one queue a link, not one per priority"),
    Variant("lowlatency-direct", delivery="direct", lowlatency=True, about="lowlatency and direct callbacks"),
    Variant("lowlatency-condition", lowlatency=True, plant_wait="condition",
            about="lowlatency and the bare plant woken by a Condition"),
    Variant("rx1-tx1-condition", runtime="(rx: (worker_threads: 1), tx: (worker_threads: 1))",
            plant_wait="condition", about="rx and tx on one thread each, and the bare plant woken by a Condition"),
)}


def variant_from_env(environ: Mapping[str, str] = os.environ) -> Variant:
    """The way of moving messages ``environ`` gives the processes launched with it (``environment``): what a
    benchmark gives its bare loop and floor beside a concord run that inherits the same switches. ValueError for a
    switch the processes would refuse."""
    from bus_config.transport.bus import delivery_from_env
    from bus_config.transport.session import lowlatency_from_env, qos_from_env

    return Variant("environment", delivery=delivery_from_env(environ), runtime=environ.get("ZENOH_RUNTIME") or None,
                   lowlatency=lowlatency_from_env(environ), qos=qos_from_env(environ),
                   about="the switches of this environment, as the launched processes inherit them")


#: what the commands that launch concord's processes say when the environment asks for zenoh's lowlatency transport
LOWLATENCY_WARNING = (
    f"{ENV_LOWLATENCY}=1 is a benchmark switch: concord's own processes can deadlock on it at their start, or hold "
    "segments still for lack of a neighbour's state (docs/bench_loop.md, \"The lowlatency transport\")"
)


def switch_warnings(variant: Variant) -> list[str]:
    """What to say, one line each, of the switches ``variant`` sets that concord's own processes do not run well on
    (the bare loop and the bus floor run on them: docs/bench_loop.md)."""
    return [LOWLATENCY_WARNING] if variant.lowlatency else []


#: what ``concord bench ab --quick`` compares when given no ``--variants``: the default against zenoh's own
#: runtimes, the default the goal of a faster bare loop was set against (docs/bench_loop.md)
QUICK_VARIANTS = ("default", "zenoh")


def distinct(variants: list[Variant]) -> list[Variant]:
    """``variants`` without any that moves messages as one before it does (``tcp`` is ``default`` while tcp is
    concord's link): what ``concord bench ab`` runs when given no ``--variants``."""
    seen: set[tuple] = set()
    out = []
    for v in variants:
        if v.settings not in seen:
            seen.add(v.settings)
            out.append(v)
    return out


def variant(name: str) -> Variant:
    """The variant called ``name``; ValueError naming the known ones."""
    try:
        return VARIANTS[name]
    except KeyError:
        raise ValueError(f"unknown variant {name!r}: use one of {', '.join(VARIANTS)}") from None
