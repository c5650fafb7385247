from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable
from typing import ClassVar as _ClassVar, Optional as _Optional

DESCRIPTOR: _descriptor.FileDescriptor

class Sense(_message.Message):
    __slots__ = ("tick", "stage", "index", "sim_time", "p", "rel", "has_prev", "has_next", "is_end", "prev_index", "next_index", "realtime", "final", "pcc", "realise")
    TICK_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_FIELD_NUMBER: _ClassVar[int]
    P_FIELD_NUMBER: _ClassVar[int]
    REL_FIELD_NUMBER: _ClassVar[int]
    HAS_PREV_FIELD_NUMBER: _ClassVar[int]
    HAS_NEXT_FIELD_NUMBER: _ClassVar[int]
    IS_END_FIELD_NUMBER: _ClassVar[int]
    PREV_INDEX_FIELD_NUMBER: _ClassVar[int]
    NEXT_INDEX_FIELD_NUMBER: _ClassVar[int]
    REALTIME_FIELD_NUMBER: _ClassVar[int]
    FINAL_FIELD_NUMBER: _ClassVar[int]
    PCC_FIELD_NUMBER: _ClassVar[int]
    REALISE_FIELD_NUMBER: _ClassVar[int]
    tick: int
    stage: int
    index: int
    sim_time: float
    p: _containers.RepeatedScalarFieldContainer[float]
    rel: _containers.RepeatedScalarFieldContainer[float]
    has_prev: bool
    has_next: bool
    is_end: bool
    prev_index: int
    next_index: int
    realtime: bool
    final: bool
    pcc: bool
    realise: str
    def __init__(self, tick: _Optional[int] = ..., stage: _Optional[int] = ..., index: _Optional[int] = ..., sim_time: _Optional[float] = ..., p: _Optional[_Iterable[float]] = ..., rel: _Optional[_Iterable[float]] = ..., has_prev: _Optional[bool] = ..., has_next: _Optional[bool] = ..., is_end: _Optional[bool] = ..., prev_index: _Optional[int] = ..., next_index: _Optional[int] = ..., realtime: _Optional[bool] = ..., final: _Optional[bool] = ..., pcc: _Optional[bool] = ..., realise: _Optional[str] = ...) -> None: ...

class State(_message.Message):
    __slots__ = ("tick", "stage", "index", "p", "rel", "waiting", "relay", "relayed")
    TICK_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    P_FIELD_NUMBER: _ClassVar[int]
    REL_FIELD_NUMBER: _ClassVar[int]
    WAITING_FIELD_NUMBER: _ClassVar[int]
    RELAY_FIELD_NUMBER: _ClassVar[int]
    RELAYED_FIELD_NUMBER: _ClassVar[int]
    tick: int
    stage: int
    index: int
    p: _containers.RepeatedScalarFieldContainer[float]
    rel: _containers.RepeatedScalarFieldContainer[float]
    waiting: bool
    relay: float
    relayed: bool
    def __init__(self, tick: _Optional[int] = ..., stage: _Optional[int] = ..., index: _Optional[int] = ..., p: _Optional[_Iterable[float]] = ..., rel: _Optional[_Iterable[float]] = ..., waiting: _Optional[bool] = ..., relay: _Optional[float] = ..., relayed: _Optional[bool] = ...) -> None: ...

class Cmd(_message.Message):
    __slots__ = ("tick", "stage", "index", "v", "omega", "null_omega", "length_rate", "bend_rate", "frame_rate", "damping", "with_term")
    TICK_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    V_FIELD_NUMBER: _ClassVar[int]
    OMEGA_FIELD_NUMBER: _ClassVar[int]
    NULL_OMEGA_FIELD_NUMBER: _ClassVar[int]
    LENGTH_RATE_FIELD_NUMBER: _ClassVar[int]
    BEND_RATE_FIELD_NUMBER: _ClassVar[int]
    FRAME_RATE_FIELD_NUMBER: _ClassVar[int]
    DAMPING_FIELD_NUMBER: _ClassVar[int]
    WITH_TERM_FIELD_NUMBER: _ClassVar[int]
    tick: int
    stage: int
    index: int
    v: _containers.RepeatedScalarFieldContainer[float]
    omega: _containers.RepeatedScalarFieldContainer[float]
    null_omega: _containers.RepeatedScalarFieldContainer[float]
    length_rate: float
    bend_rate: float
    frame_rate: float
    damping: float
    with_term: bool
    def __init__(self, tick: _Optional[int] = ..., stage: _Optional[int] = ..., index: _Optional[int] = ..., v: _Optional[_Iterable[float]] = ..., omega: _Optional[_Iterable[float]] = ..., null_omega: _Optional[_Iterable[float]] = ..., length_rate: _Optional[float] = ..., bend_rate: _Optional[float] = ..., frame_rate: _Optional[float] = ..., damping: _Optional[float] = ..., with_term: _Optional[bool] = ...) -> None: ...

class LeaderTerm(_message.Message):
    __slots__ = ("tick", "stage", "index", "u", "waypoint", "error")
    TICK_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    U_FIELD_NUMBER: _ClassVar[int]
    WAYPOINT_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    tick: int
    stage: int
    index: int
    u: _containers.RepeatedScalarFieldContainer[float]
    waypoint: int
    error: float
    def __init__(self, tick: _Optional[int] = ..., stage: _Optional[int] = ..., index: _Optional[int] = ..., u: _Optional[_Iterable[float]] = ..., waypoint: _Optional[int] = ..., error: _Optional[float] = ...) -> None: ...

class Tip(_message.Message):
    __slots__ = ("tick", "stage", "sim_time", "tip", "r_end", "segments", "end_index", "realtime")
    TICK_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_FIELD_NUMBER: _ClassVar[int]
    TIP_FIELD_NUMBER: _ClassVar[int]
    R_END_FIELD_NUMBER: _ClassVar[int]
    SEGMENTS_FIELD_NUMBER: _ClassVar[int]
    END_INDEX_FIELD_NUMBER: _ClassVar[int]
    REALTIME_FIELD_NUMBER: _ClassVar[int]
    tick: int
    stage: int
    sim_time: float
    tip: _containers.RepeatedScalarFieldContainer[float]
    r_end: _containers.RepeatedScalarFieldContainer[float]
    segments: int
    end_index: int
    realtime: bool
    def __init__(self, tick: _Optional[int] = ..., stage: _Optional[int] = ..., sim_time: _Optional[float] = ..., tip: _Optional[_Iterable[float]] = ..., r_end: _Optional[_Iterable[float]] = ..., segments: _Optional[int] = ..., end_index: _Optional[int] = ..., realtime: _Optional[bool] = ...) -> None: ...

class Target(_message.Message):
    __slots__ = ("points", "gamma", "sender")
    POINTS_FIELD_NUMBER: _ClassVar[int]
    GAMMA_FIELD_NUMBER: _ClassVar[int]
    SENDER_FIELD_NUMBER: _ClassVar[int]
    points: _containers.RepeatedScalarFieldContainer[float]
    gamma: float
    sender: str
    def __init__(self, points: _Optional[_Iterable[float]] = ..., gamma: _Optional[float] = ..., sender: _Optional[str] = ...) -> None: ...

class Event(_message.Message):
    __slots__ = ("tick", "sim_time", "kind", "source", "segment", "detail")
    TICK_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_FIELD_NUMBER: _ClassVar[int]
    DETAIL_FIELD_NUMBER: _ClassVar[int]
    tick: int
    sim_time: float
    kind: str
    source: str
    segment: int
    detail: str
    def __init__(self, tick: _Optional[int] = ..., sim_time: _Optional[float] = ..., kind: _Optional[str] = ..., source: _Optional[str] = ..., segment: _Optional[int] = ..., detail: _Optional[str] = ...) -> None: ...

class Control(_message.Message):
    __slots__ = ("command", "sender")
    COMMAND_FIELD_NUMBER: _ClassVar[int]
    SENDER_FIELD_NUMBER: _ClassVar[int]
    command: str
    sender: str
    def __init__(self, command: _Optional[str] = ..., sender: _Optional[str] = ...) -> None: ...

class Claim(_message.Message):
    __slots__ = ("claimer",)
    CLAIMER_FIELD_NUMBER: _ClassVar[int]
    claimer: str
    def __init__(self, claimer: _Optional[str] = ...) -> None: ...

class ClaimReply(_message.Message):
    __slots__ = ("claimer", "index", "is_end", "hold")
    CLAIMER_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    IS_END_FIELD_NUMBER: _ClassVar[int]
    HOLD_FIELD_NUMBER: _ClassVar[int]
    claimer: str
    index: int
    is_end: bool
    hold: float
    def __init__(self, claimer: _Optional[str] = ..., index: _Optional[int] = ..., is_end: _Optional[bool] = ..., hold: _Optional[float] = ...) -> None: ...
