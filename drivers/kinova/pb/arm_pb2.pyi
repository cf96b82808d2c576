from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ProtocolVersion(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PROTOCOL_VERSION_UNSPECIFIED: _ClassVar[ProtocolVersion]
    PROTOCOL_VERSION_CURRENT: _ClassVar[ProtocolVersion]

class ArmState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ARM_STATE_UNSPECIFIED: _ClassVar[ArmState]
    ARM_STATE_READY: _ClassVar[ArmState]
    ARM_STATE_PREPROCESSING: _ClassVar[ArmState]
    ARM_STATE_MOVING: _ClassVar[ArmState]
    ARM_STATE_STOPPING: _ClassVar[ArmState]
    ARM_STATE_IN_FAULT: _ClassVar[ArmState]
    ARM_STATE_EMERGENCY_STOPPED: _ClassVar[ArmState]
    ARM_STATE_DISCONNECTED: _ClassVar[ArmState]

class ReasonCode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    REASON_NONE: _ClassVar[ReasonCode]
    REASON_INVALID_JOINT_SPEED: _ClassVar[ReasonCode]
    REASON_INVALID_JOINT_ACCELERATION: _ClassVar[ReasonCode]
    REASON_CONTROL_WRONG_STARTING_POINT: _ClassVar[ReasonCode]
    REASON_ROBOT_IN_FAULT: _ClassVar[ReasonCode]
    REASON_WRONG_SERVOING_MODE: _ClassVar[ReasonCode]
    REASON_STOPPED: _ClassVar[ReasonCode]
    REASON_EMERGENCY_STOP: _ClassVar[ReasonCode]
    REASON_WATCHDOG: _ClassVar[ReasonCode]
    REASON_FOLLOWING_ERROR: _ClassVar[ReasonCode]
    REASON_JOINT_LIMIT: _ClassVar[ReasonCode]
    REASON_BUSY: _ClassVar[ReasonCode]
    REASON_WRONG_STARTING_SPEED: _ClassVar[ReasonCode]
    REASON_INVALID_TRAJECTORY: _ClassVar[ReasonCode]
    REASON_ACTUATOR_FAULT: _ClassVar[ReasonCode]
    REASON_NOT_CONTROLLER: _ClassVar[ReasonCode]
    REASON_TIMEOUT: _ClassVar[ReasonCode]
    REASON_SHUTDOWN: _ClassVar[ReasonCode]
    REASON_SAFETY_THRESHOLD: _ClassVar[ReasonCode]
    REASON_BACKEND_ERROR: _ClassVar[ReasonCode]
    REASON_WORKSPACE: _ClassVar[ReasonCode]

class ExecutionPhase(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    EXECUTION_PHASE_UNSPECIFIED: _ClassVar[ExecutionPhase]
    EXECUTION_PHASE_ACCEPTED: _ClassVar[ExecutionPhase]
    EXECUTION_PHASE_PREPROCESS_END: _ClassVar[ExecutionPhase]
    EXECUTION_PHASE_STARTED: _ClassVar[ExecutionPhase]
    EXECUTION_PHASE_PROGRESS: _ClassVar[ExecutionPhase]
    EXECUTION_PHASE_COMPLETED: _ClassVar[ExecutionPhase]
    EXECUTION_PHASE_ABORTED: _ClassVar[ExecutionPhase]
PROTOCOL_VERSION_UNSPECIFIED: ProtocolVersion
PROTOCOL_VERSION_CURRENT: ProtocolVersion
ARM_STATE_UNSPECIFIED: ArmState
ARM_STATE_READY: ArmState
ARM_STATE_PREPROCESSING: ArmState
ARM_STATE_MOVING: ArmState
ARM_STATE_STOPPING: ArmState
ARM_STATE_IN_FAULT: ArmState
ARM_STATE_EMERGENCY_STOPPED: ArmState
ARM_STATE_DISCONNECTED: ArmState
REASON_NONE: ReasonCode
REASON_INVALID_JOINT_SPEED: ReasonCode
REASON_INVALID_JOINT_ACCELERATION: ReasonCode
REASON_CONTROL_WRONG_STARTING_POINT: ReasonCode
REASON_ROBOT_IN_FAULT: ReasonCode
REASON_WRONG_SERVOING_MODE: ReasonCode
REASON_STOPPED: ReasonCode
REASON_EMERGENCY_STOP: ReasonCode
REASON_WATCHDOG: ReasonCode
REASON_FOLLOWING_ERROR: ReasonCode
REASON_JOINT_LIMIT: ReasonCode
REASON_BUSY: ReasonCode
REASON_WRONG_STARTING_SPEED: ReasonCode
REASON_INVALID_TRAJECTORY: ReasonCode
REASON_ACTUATOR_FAULT: ReasonCode
REASON_NOT_CONTROLLER: ReasonCode
REASON_TIMEOUT: ReasonCode
REASON_SHUTDOWN: ReasonCode
REASON_SAFETY_THRESHOLD: ReasonCode
REASON_BACKEND_ERROR: ReasonCode
REASON_WORKSPACE: ReasonCode
EXECUTION_PHASE_UNSPECIFIED: ExecutionPhase
EXECUTION_PHASE_ACCEPTED: ExecutionPhase
EXECUTION_PHASE_PREPROCESS_END: ExecutionPhase
EXECUTION_PHASE_STARTED: ExecutionPhase
EXECUTION_PHASE_PROGRESS: ExecutionPhase
EXECUTION_PHASE_COMPLETED: ExecutionPhase
EXECUTION_PHASE_ABORTED: ExecutionPhase

class Fault(_message.Message):
    __slots__ = ("code", "joint", "text")
    CODE_FIELD_NUMBER: _ClassVar[int]
    JOINT_FIELD_NUMBER: _ClassVar[int]
    TEXT_FIELD_NUMBER: _ClassVar[int]
    code: ReasonCode
    joint: int
    text: str
    def __init__(self, code: _Optional[_Union[ReasonCode, str]] = ..., joint: _Optional[int] = ..., text: _Optional[str] = ...) -> None: ...

class Transform(_message.Message):
    __slots__ = ("m",)
    M_FIELD_NUMBER: _ClassVar[int]
    m: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, m: _Optional[_Iterable[float]] = ...) -> None: ...

class StateRequest(_message.Message):
    __slots__ = ("rate_hz",)
    RATE_HZ_FIELD_NUMBER: _ClassVar[int]
    rate_hz: float
    def __init__(self, rate_hz: _Optional[float] = ...) -> None: ...

class JointState(_message.Message):
    __slots__ = ("sequence", "capture_time_s", "backend_time_s", "positions_rad", "velocities_rad_s", "torques_nm", "arm_state", "active_faults", "warnings", "tool_pose", "executing")
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    CAPTURE_TIME_S_FIELD_NUMBER: _ClassVar[int]
    BACKEND_TIME_S_FIELD_NUMBER: _ClassVar[int]
    POSITIONS_RAD_FIELD_NUMBER: _ClassVar[int]
    VELOCITIES_RAD_S_FIELD_NUMBER: _ClassVar[int]
    TORQUES_NM_FIELD_NUMBER: _ClassVar[int]
    ARM_STATE_FIELD_NUMBER: _ClassVar[int]
    ACTIVE_FAULTS_FIELD_NUMBER: _ClassVar[int]
    WARNINGS_FIELD_NUMBER: _ClassVar[int]
    TOOL_POSE_FIELD_NUMBER: _ClassVar[int]
    EXECUTING_FIELD_NUMBER: _ClassVar[int]
    sequence: int
    capture_time_s: float
    backend_time_s: float
    positions_rad: _containers.RepeatedScalarFieldContainer[float]
    velocities_rad_s: _containers.RepeatedScalarFieldContainer[float]
    torques_nm: _containers.RepeatedScalarFieldContainer[float]
    arm_state: ArmState
    active_faults: _containers.RepeatedCompositeFieldContainer[Fault]
    warnings: _containers.RepeatedCompositeFieldContainer[Fault]
    tool_pose: Transform
    executing: bool
    def __init__(self, sequence: _Optional[int] = ..., capture_time_s: _Optional[float] = ..., backend_time_s: _Optional[float] = ..., positions_rad: _Optional[_Iterable[float]] = ..., velocities_rad_s: _Optional[_Iterable[float]] = ..., torques_nm: _Optional[_Iterable[float]] = ..., arm_state: _Optional[_Union[ArmState, str]] = ..., active_faults: _Optional[_Iterable[_Union[Fault, _Mapping]]] = ..., warnings: _Optional[_Iterable[_Union[Fault, _Mapping]]] = ..., tool_pose: _Optional[_Union[Transform, _Mapping]] = ..., executing: _Optional[bool] = ...) -> None: ...

class JointTrajectory(_message.Message):
    __slots__ = ("dof", "t_s", "q_rad", "qd_rad_s", "qdd_rad_s2")
    DOF_FIELD_NUMBER: _ClassVar[int]
    T_S_FIELD_NUMBER: _ClassVar[int]
    Q_RAD_FIELD_NUMBER: _ClassVar[int]
    QD_RAD_S_FIELD_NUMBER: _ClassVar[int]
    QDD_RAD_S2_FIELD_NUMBER: _ClassVar[int]
    dof: int
    t_s: _containers.RepeatedScalarFieldContainer[float]
    q_rad: _containers.RepeatedScalarFieldContainer[float]
    qd_rad_s: _containers.RepeatedScalarFieldContainer[float]
    qdd_rad_s2: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, dof: _Optional[int] = ..., t_s: _Optional[_Iterable[float]] = ..., q_rad: _Optional[_Iterable[float]] = ..., qd_rad_s: _Optional[_Iterable[float]] = ..., qdd_rad_s2: _Optional[_Iterable[float]] = ...) -> None: ...

class ExecuteRequest(_message.Message):
    __slots__ = ("lease_token", "trajectory", "fingerprint")
    LEASE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    FINGERPRINT_FIELD_NUMBER: _ClassVar[int]
    lease_token: str
    trajectory: JointTrajectory
    fingerprint: bytes
    def __init__(self, lease_token: _Optional[str] = ..., trajectory: _Optional[_Union[JointTrajectory, _Mapping]] = ..., fingerprint: _Optional[bytes] = ...) -> None: ...

class ExecutionUpdate(_message.Message):
    __slots__ = ("phase", "progress", "elapsed_s", "reason", "text", "max_following_error_rad", "positions_rad", "execution_id")
    PHASE_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_FIELD_NUMBER: _ClassVar[int]
    ELAPSED_S_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    TEXT_FIELD_NUMBER: _ClassVar[int]
    MAX_FOLLOWING_ERROR_RAD_FIELD_NUMBER: _ClassVar[int]
    POSITIONS_RAD_FIELD_NUMBER: _ClassVar[int]
    EXECUTION_ID_FIELD_NUMBER: _ClassVar[int]
    phase: ExecutionPhase
    progress: float
    elapsed_s: float
    reason: ReasonCode
    text: str
    max_following_error_rad: float
    positions_rad: _containers.RepeatedScalarFieldContainer[float]
    execution_id: int
    def __init__(self, phase: _Optional[_Union[ExecutionPhase, str]] = ..., progress: _Optional[float] = ..., elapsed_s: _Optional[float] = ..., reason: _Optional[_Union[ReasonCode, str]] = ..., text: _Optional[str] = ..., max_following_error_rad: _Optional[float] = ..., positions_rad: _Optional[_Iterable[float]] = ..., execution_id: _Optional[int] = ...) -> None: ...

class LeaseRequest(_message.Message):
    __slots__ = ("lease_token",)
    LEASE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    lease_token: str
    def __init__(self, lease_token: _Optional[str] = ...) -> None: ...

class AcquireControlRequest(_message.Message):
    __slots__ = ("client_name", "lease_token")
    CLIENT_NAME_FIELD_NUMBER: _ClassVar[int]
    LEASE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    client_name: str
    lease_token: str
    def __init__(self, client_name: _Optional[str] = ..., lease_token: _Optional[str] = ...) -> None: ...

class Lease(_message.Message):
    __slots__ = ("granted", "lease_token", "lease_timeout_s", "watchdog_timeout_s", "reason", "text")
    GRANTED_FIELD_NUMBER: _ClassVar[int]
    LEASE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    LEASE_TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    WATCHDOG_TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    TEXT_FIELD_NUMBER: _ClassVar[int]
    granted: bool
    lease_token: str
    lease_timeout_s: float
    watchdog_timeout_s: float
    reason: ReasonCode
    text: str
    def __init__(self, granted: _Optional[bool] = ..., lease_token: _Optional[str] = ..., lease_timeout_s: _Optional[float] = ..., watchdog_timeout_s: _Optional[float] = ..., reason: _Optional[_Union[ReasonCode, str]] = ..., text: _Optional[str] = ...) -> None: ...

class CommandReply(_message.Message):
    __slots__ = ("ok", "reason", "text")
    OK_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    TEXT_FIELD_NUMBER: _ClassVar[int]
    ok: bool
    reason: ReasonCode
    text: str
    def __init__(self, ok: _Optional[bool] = ..., reason: _Optional[_Union[ReasonCode, str]] = ..., text: _Optional[str] = ...) -> None: ...

class KeepAliveRequest(_message.Message):
    __slots__ = ("lease_token", "sequence", "client_time_s")
    LEASE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    CLIENT_TIME_S_FIELD_NUMBER: _ClassVar[int]
    lease_token: str
    sequence: int
    client_time_s: float
    def __init__(self, lease_token: _Optional[str] = ..., sequence: _Optional[int] = ..., client_time_s: _Optional[float] = ...) -> None: ...

class KeepAliveReply(_message.Message):
    __slots__ = ("sequence", "lease_valid", "reason", "backend_time_s")
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    LEASE_VALID_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    BACKEND_TIME_S_FIELD_NUMBER: _ClassVar[int]
    sequence: int
    lease_valid: bool
    reason: ReasonCode
    backend_time_s: float
    def __init__(self, sequence: _Optional[int] = ..., lease_valid: _Optional[bool] = ..., reason: _Optional[_Union[ReasonCode, str]] = ..., backend_time_s: _Optional[float] = ...) -> None: ...

class InfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class JointLimits(_message.Message):
    __slots__ = ("position_min_rad", "position_max_rad", "velocity_max_rad_s", "acceleration_max_rad_s2")
    POSITION_MIN_RAD_FIELD_NUMBER: _ClassVar[int]
    POSITION_MAX_RAD_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_MAX_RAD_S_FIELD_NUMBER: _ClassVar[int]
    ACCELERATION_MAX_RAD_S2_FIELD_NUMBER: _ClassVar[int]
    position_min_rad: _containers.RepeatedScalarFieldContainer[float]
    position_max_rad: _containers.RepeatedScalarFieldContainer[float]
    velocity_max_rad_s: _containers.RepeatedScalarFieldContainer[float]
    acceleration_max_rad_s2: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, position_min_rad: _Optional[_Iterable[float]] = ..., position_max_rad: _Optional[_Iterable[float]] = ..., velocity_max_rad_s: _Optional[_Iterable[float]] = ..., acceleration_max_rad_s2: _Optional[_Iterable[float]] = ...) -> None: ...

class ArmInfo(_message.Message):
    __slots__ = ("protocol_version", "model", "dof", "limits", "firmware_version", "bridge_version", "time_scale", "backend", "device", "watchdog_timeout_s", "lease_timeout_s", "start_tolerance_rad", "min_state_rate_hz", "max_state_rate_hz", "default_state_rate_hz", "server_identity")
    PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    DOF_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    FIRMWARE_VERSION_FIELD_NUMBER: _ClassVar[int]
    BRIDGE_VERSION_FIELD_NUMBER: _ClassVar[int]
    TIME_SCALE_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    WATCHDOG_TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    LEASE_TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    START_TOLERANCE_RAD_FIELD_NUMBER: _ClassVar[int]
    MIN_STATE_RATE_HZ_FIELD_NUMBER: _ClassVar[int]
    MAX_STATE_RATE_HZ_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_STATE_RATE_HZ_FIELD_NUMBER: _ClassVar[int]
    SERVER_IDENTITY_FIELD_NUMBER: _ClassVar[int]
    protocol_version: int
    model: str
    dof: int
    limits: JointLimits
    firmware_version: str
    bridge_version: str
    time_scale: float
    backend: str
    device: str
    watchdog_timeout_s: float
    lease_timeout_s: float
    start_tolerance_rad: float
    min_state_rate_hz: float
    max_state_rate_hz: float
    default_state_rate_hz: float
    server_identity: str
    def __init__(self, protocol_version: _Optional[int] = ..., model: _Optional[str] = ..., dof: _Optional[int] = ..., limits: _Optional[_Union[JointLimits, _Mapping]] = ..., firmware_version: _Optional[str] = ..., bridge_version: _Optional[str] = ..., time_scale: _Optional[float] = ..., backend: _Optional[str] = ..., device: _Optional[str] = ..., watchdog_timeout_s: _Optional[float] = ..., lease_timeout_s: _Optional[float] = ..., start_tolerance_rad: _Optional[float] = ..., min_state_rate_hz: _Optional[float] = ..., max_state_rate_hz: _Optional[float] = ..., default_state_rate_hz: _Optional[float] = ..., server_identity: _Optional[str] = ...) -> None: ...

class CameraIntrinsics(_message.Message):
    __slots__ = ("width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "k3", "p1", "p2")
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    K1_FIELD_NUMBER: _ClassVar[int]
    K2_FIELD_NUMBER: _ClassVar[int]
    K3_FIELD_NUMBER: _ClassVar[int]
    P1_FIELD_NUMBER: _ClassVar[int]
    P2_FIELD_NUMBER: _ClassVar[int]
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float
    k2: float
    k3: float
    p1: float
    p2: float
    def __init__(self, width: _Optional[int] = ..., height: _Optional[int] = ..., fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ..., k1: _Optional[float] = ..., k2: _Optional[float] = ..., k3: _Optional[float] = ..., p1: _Optional[float] = ..., p2: _Optional[float] = ...) -> None: ...

class CameraCalibrationReply(_message.Message):
    __slots__ = ("color", "depth", "T_color_depth")
    COLOR_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    T_COLOR_DEPTH_FIELD_NUMBER: _ClassVar[int]
    color: CameraIntrinsics
    depth: CameraIntrinsics
    T_color_depth: Transform
    def __init__(self, color: _Optional[_Union[CameraIntrinsics, _Mapping]] = ..., depth: _Optional[_Union[CameraIntrinsics, _Mapping]] = ..., T_color_depth: _Optional[_Union[Transform, _Mapping]] = ...) -> None: ...

class CameraCalibrationRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class EmergencyStopRequest(_message.Message):
    __slots__ = ("client_name",)
    CLIENT_NAME_FIELD_NUMBER: _ClassVar[int]
    client_name: str
    def __init__(self, client_name: _Optional[str] = ...) -> None: ...
