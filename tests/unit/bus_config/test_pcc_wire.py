"""The PCC plant's wire fields (bus_config/wire/concord.proto, codec.py; docs/design.md, "PCC plant"):
``Cmd.length_rate``, ``bend_rate``, ``frame_rate``, ``damping`` (all four or none, finite, the damping not
negative), ``State.relay`` (finite) and ``State.relayed``; every bit kept; a plant of the paper's model takes
a PCC command's ``(v, omega)`` and ignores the rest; the processes' ``--plant`` and ``--realise`` flags.
"""

from __future__ import annotations

import itertools
import math
import struct

import numpy as np
import pytest

from bus_config.wire import codec
from bus_config.wire import concord_pb2 as pb
from bus_config.wire.codec import PCC_FIELDS, BadMessage
from concord.config import make_config
from concord.sim.loopback import LoopbackRun
from concord.sim.vectorised import simulate
from segment_agent.core import AgentCore

V, W = [0.1, -0.2, 0.0], [0.0, 0.0, 0.3]
PCC = (0.25, -1.5, 0.75, 0.0)


def reason(kind: str, payload: bytes) -> str:
    with pytest.raises(BadMessage) as info:
        codec.decode(kind, payload, index=2)
    return info.value.reason


def cmd_with(**fields: float) -> bytes:
    msg = pb.Cmd(tick=3, stage=0, index=2, v=V, omega=W)
    for name, value in fields.items():
        setattr(msg, name, value)
    return msg.SerializeToString()


def test_a_pcc_command_keeps_every_bit() -> None:
    odd = (math.nextafter(1.0, 2.0), -5e-324, -0.0, 1.7976931348623157e308)
    msg = codec.decode("cmd", codec.encode_cmd(3, 0, 2, V, W, None, odd), index=2)
    assert all(msg.HasField(name) for name in PCC_FIELDS)
    got = (msg.length_rate, msg.bend_rate, msg.frame_rate, msg.damping)
    assert [struct.pack("<d", x) for x in got] == [struct.pack("<d", x) for x in odd]
    plain = codec.decode("cmd", codec.encode_cmd(3, 0, 2, V, W), index=2)
    assert not any(plain.HasField(name) for name in PCC_FIELDS)


@pytest.mark.parametrize("present", [f for k in range(1, 4) for f in itertools.combinations(PCC_FIELDS, k)])
def test_a_pcc_command_carries_all_four_fields_or_none(present: tuple[str, ...]) -> None:
    assert reason("cmd", cmd_with(**dict.fromkeys(present, 0.5))) == "size"


@pytest.mark.parametrize("name", PCC_FIELDS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_each_pcc_field_is_finite(name: str, bad: float) -> None:
    fields = dict(zip(PCC_FIELDS, PCC, strict=True))
    fields[name] = bad
    assert reason("cmd", cmd_with(**fields)) == "nonfinite"


def test_the_damping_is_not_negative() -> None:
    fields = dict(zip(PCC_FIELDS, PCC, strict=True))
    assert reason("cmd", cmd_with(**{**fields, "damping": -1e-300})) == "value"
    for fine in (0.0, -0.0, 0.1):
        assert codec.decode("cmd", cmd_with(**{**fields, "damping": fine}), index=2).damping == fine


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_states_relay_is_finite(bad: float) -> None:
    r = np.eye(3)
    assert reason("state", codec.encode_state(3, 0, 2, V, r, relay=bad)) == "nonfinite"


def test_a_states_relay_keeps_its_bits_and_its_mark() -> None:
    r = np.eye(3)
    x = math.nextafter(0.3, 1.0)
    msg = codec.decode("state", codec.encode_state(3, 0, 2, V, r, relay=x, relayed=True), index=2)
    assert msg.relay == x and msg.relayed
    plain = codec.decode("state", codec.encode_state(3, 0, 2, V, r), index=2)
    assert plain.relay == 0.0 and not plain.relayed


class PccAgentsOnThePapersPlant(LoopbackRun):
    """Agents that realise for a PCC plant, under the plant of the paper's model."""

    def agent(self, i: int) -> AgentCore:
        return AgentCore(i, self.cfg.mode, robot=self.robot, log=self.log, realise="exact")


def test_a_plant_of_the_papers_model_takes_a_pcc_commands_v_and_omega_and_ignores_the_rest() -> None:
    """What an older plant (whose senses do not say its kind) does with the new fields: nothing; it integrates
    ``(v, omega)``, so the run is the paper's (the in-process simulation, bit for bit)."""
    cfg = make_config(None, {"segments": 4, "duration": 0.3, "shape": "free", "target": [-1.0, 3.0]})
    run = PccAgentsOnThePapersPlant(cfg, cfg.waypoints())
    run.plant.PCC = None  # its senses leave the field out
    result = run.run()
    assert result["rejected"] == 0 and all(a.realise == "exact" for a in run.agents.values())
    assert np.array_equal(np.array(result["tips"]), simulate(cfg, cfg.waypoints(), record_chords=False).tips)


def test_the_processes_take_plant_and_realise_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    from plant import process as plant_process
    from segment_agent import process as agent_process

    args = agent_process.build_parser().parse_args(["--index", "2", "--plant", "pcc", "--realise", "late"])
    assert (args.plant, args.realise) == ("pcc", "late")
    monkeypatch.setenv("CONCORD_REALISE", "naive")
    assert agent_process.build_parser().parse_args(["--index", "2"]).realise == "naive"
    parser = plant_process.build_parser()
    args = parser.parse_args(["--plant", "pcc", "--integrator", "rk4"])
    assert "euler" in plant_process._refused(args, parser)
    assert plant_process._refused(parser.parse_args(["--plant", "pcc"]), parser) is None
