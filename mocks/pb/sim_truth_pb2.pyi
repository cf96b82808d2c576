from woundscan.drivers.kinova.pb import arm_pb2 as _arm_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class InjectedFault(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    INJECTED_FAULT_NONE: _ClassVar[InjectedFault]
    INJECTED_FAULT_BLOCK_JOINT: _ClassVar[InjectedFault]
    INJECTED_FAULT_ACTUATOR: _ClassVar[InjectedFault]
    INJECTED_FAULT_STALL_STATE: _ClassVar[InjectedFault]
INJECTED_FAULT_NONE: InjectedFault
INJECTED_FAULT_BLOCK_JOINT: InjectedFault
INJECTED_FAULT_ACTUATOR: InjectedFault
INJECTED_FAULT_STALL_STATE: InjectedFault

class InjectFaultRequest(_message.Message):
    __slots__ = ("fault", "joint", "duration_s")
    FAULT_FIELD_NUMBER: _ClassVar[int]
    JOINT_FIELD_NUMBER: _ClassVar[int]
    DURATION_S_FIELD_NUMBER: _ClassVar[int]
    fault: InjectedFault
    joint: int
    duration_s: float
    def __init__(self, fault: _Optional[_Union[InjectedFault, str]] = ..., joint: _Optional[int] = ..., duration_s: _Optional[float] = ...) -> None: ...

class TrueStateRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class TrueState(_message.Message):
    __slots__ = ("backend_time_s", "positions_rad", "velocities_rad_s", "last_keepalive_backend_s", "arm_state", "commanded_positions_rad")
    BACKEND_TIME_S_FIELD_NUMBER: _ClassVar[int]
    POSITIONS_RAD_FIELD_NUMBER: _ClassVar[int]
    VELOCITIES_RAD_S_FIELD_NUMBER: _ClassVar[int]
    LAST_KEEPALIVE_BACKEND_S_FIELD_NUMBER: _ClassVar[int]
    ARM_STATE_FIELD_NUMBER: _ClassVar[int]
    COMMANDED_POSITIONS_RAD_FIELD_NUMBER: _ClassVar[int]
    backend_time_s: float
    positions_rad: _containers.RepeatedScalarFieldContainer[float]
    velocities_rad_s: _containers.RepeatedScalarFieldContainer[float]
    last_keepalive_backend_s: float
    arm_state: _arm_pb2.ArmState
    commanded_positions_rad: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, backend_time_s: _Optional[float] = ..., positions_rad: _Optional[_Iterable[float]] = ..., velocities_rad_s: _Optional[_Iterable[float]] = ..., last_keepalive_backend_s: _Optional[float] = ..., arm_state: _Optional[_Union[_arm_pb2.ArmState, str]] = ..., commanded_positions_rad: _Optional[_Iterable[float]] = ...) -> None: ...
