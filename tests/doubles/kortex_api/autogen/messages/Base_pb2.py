from kortex_api.autogen.messages._msg import Enum, Message, export
from kortex_api.autogen.messages.Common_pb2 import (  # noqa: F401  (public import, as in Base.proto)
    ArmState, Connection, NotificationHandle, NotificationOptions, Timestamp)
from kortex_api.autogen.messages import Common_pb2 as _common

for _k, _v in _common.ArmState.items():
    globals()[_k] = _v

ActionEvent = export(globals(), Enum("ActionEvent", {
    "UNSPECIFIED_ACTION_EVENT": 0, "ACTION_END": 1, "ACTION_ABORT": 2, "ACTION_PAUSE": 3, "ACTION_START": 4,
    "ACTION_PREPROCESS_START": 5, "ACTION_PREPROCESS_ABORT": 6, "ACTION_PREPROCESS_END": 7,
    "ACTION_POSTPROCESS_START": 8, "ACTION_POSTPROCESS_ABORT": 9, "ACTION_POSTPROCESS_END": 10,
    "ACTION_FEEDBACK": 11}))

ServoingMode = export(globals(), Enum("ServoingMode", {
    "UNSPECIFIED_SERVOING_MODE": 0, "SINGLE_LEVEL_SERVOING": 2, "LOW_LEVEL_SERVOING": 3, "BYPASS_SERVOING": 4}))

# Base.proto `enum TrajectoryErrorType` (allow_alias): every name of Kinova-kortex2_Gen3_G3L
# api_python/doc/markdown/enums/Base/TrajectoryErrorType.md, current name first, then the deprecated
# alias of the same number. Which alias the real wheel's Name() returns depends on the protobuf
# implementation, so the bridge must map numbers, not names.
TrajectoryErrorType = export(globals(), Enum("TrajectoryErrorType", {
    "TRAJECTORY_ERROR_TYPE_UNSPECIFIED": 0, "TRAJECTORY_ERROR_TYPE_OUTSIDE_WORKSPACE": 1,
    "TRAJECTORY_ERROR_TYPE_ACTUATOR_COUNT_MISMATCH": 2, "TRAJECTORY_ERROR_TYPE_INVALID_DURATION": 3,
    "TRAJECTORY_ERROR_TYPE_JOINT_NO_MOTION": 4, "TRAJECTORY_ERROR_TYPE_ZERO_DISTANCE": 4,
    "TRAJECTORY_ERROR_TYPE_INVALID_JOINT_SPEED": 5, "TRAJECTORY_ERROR_TYPE_INVALID_SPEED": 5,
    "TRAJECTORY_ERROR_TYPE_LARGE_SPEED": 6,
    "TRAJECTORY_ERROR_TYPE_INVALID_JOINT_ACCELERATION": 7, "TRAJECTORY_ERROR_TYPE_INVALID_ACCELERATION": 7,
    "TRAJECTORY_ERROR_TYPE_INVALID_TIME_STEP": 8,
    "TRAJECTORY_ERROR_TYPE_INVALID_TRAJECTORY_SIZE": 9, "TRAJECTORY_ERROR_TYPE_LARGE_SIZE": 9,
    "TRAJECTORY_ERROR_TYPE_WRONG_MODE": 10,
    "TRAJECTORY_ERROR_TYPE_INVALID_JOINT_POSITION": 11, "TRAJECTORY_ERROR_TYPE_JOINT_POSITION_LIMIT": 11,
    "TRAJECTORY_ERROR_TYPE_FILE_ERROR": 12, "TRAJECTORY_ERROR_TYPE_NO_FILE_IN_MEMORY": 13,
    "TRAJECTORY_ERROR_TYPE_INDEX_OUT_OF_TRAJ": 14,
    "TRAJECTORY_ERROR_TYPE_TRAJECTORY_ALREADY_RUNNING": 15, "TRAJECTORY_ERROR_TYPE_ALREADY_RUNNING": 15,
    "TRAJECTORY_ERROR_TYPE_WRONG_STARTING_POINT": 16, "TRAJECTORY_ERROR_TYPE_CARTESIAN_CANNOT_START": 17,
    "TRAJECTORY_ERROR_TYPE_WRONG_STARTING_SPEED": 18, "TRAJECTORY_ERROR_TYPE_INVALID_POSITION": 19,
    "TRAJECTORY_ERROR_TYPE_INVALID_CARTESIAN_POSITION": 20, "TRAJECTORY_ERROR_TYPE_INVALID_CARTESIAN_ORIENTATION": 21,
    "TRAJECTORY_ERROR_TYPE_INVALID_CARTESIAN_LINEAR_VELOCITY": 22,
    "TRAJECTORY_ERROR_TYPE_INVALID_CARTESIAN_ANGULAR_VELOCITY": 23, "TRAJECTORY_ERROR_TYPE_INVALID_JOINT_TORQUE": 24,
    "TRAJECTORY_ERROR_TYPE_MULTIPLE_WAYPOINT_TYPE_LIST": 25, "TRAJECTORY_ERROR_TYPE_INITIAL_WAYPOINT_NO_STOP": 26,
    "TRAJECTORY_ERROR_TYPE_FINAL_WAYPOINT_NO_STOP": 27, "TRAJECTORY_ERROR_TYPE_INVALID_BLENDING_RADIUS": 28,
    "TRAJECTORY_ERROR_TYPE_INVALID_REFERENCE_FRAME": 29,
    "TRAJECTORY_ERROR_TYPE_NUMERICAL_ERROR_IMPOSSIBLE_TRAJECTORY": 30}))

TrajectoryErrorIdentifier = export(globals(), Enum("TrajectoryErrorIdentifier", {
    "TRAJECTORY_ERROR_IDENTIFIER_UNSPECIFIED": 0, "TRAJECTORY_ERROR_IDENTIFIER_UNAPPLICABLE": 1,
    "TRAJECTORY_ERROR_IDENTIFIER_TIME": 2, "TRAJECTORY_ERROR_IDENTIFIER_POSITION": 3,
    "TRAJECTORY_ERROR_IDENTIFIER_VELOCITY": 4, "TRAJECTORY_ERROR_IDENTIFIER_ACCELERATION": 5}))


class ServoingModeInformation(Message):
    _fields = {"servoing_mode": 0}


class ArmStateInformation(Message):
    _fields = {"active_state": 0, "connection": Connection}


class ActuatorInformation(Message):
    _fields = {"count": 0}


class AngularWaypoint(Message):
    _fields = {"angles": [], "maximum_velocities": [], "duration": 0.0}


class Waypoint(Message):
    _fields = {"name": "", "angular_waypoint": AngularWaypoint}


class WaypointList(Message):
    _fields = {"waypoints": [Waypoint], "duration": 0.0, "use_optimal_blending": False}


# TrajectoryErrorElement.md: ``index`` is the actuator (0-based), ``waypoint_index`` the waypoint;
# error_value / min_value / max_value are the offending value and the permitted range.
class TrajectoryErrorElement(Message):
    _fields = {"error_type": 0, "error_identifier": 0, "error_value": 0.0, "min_value": 0.0, "max_value": 0.0,
               "index": 0, "message": "", "waypoint_index": 0}


class TrajectoryErrorReport(Message):
    _fields = {"trajectory_error_elements": [TrajectoryErrorElement]}


class WaypointValidationReport(Message):
    _fields = {"trajectory_error_report": TrajectoryErrorReport, "optimal_waypoint_list": WaypointList}


class ActionHandle(Message):
    _fields = {"identifier": 0, "action_type": 0, "permission": 0}


class ActionNotification(Message):
    _fields = {"action_event": 0, "handle": ActionHandle, "timestamp": Timestamp, "user_handle": 0,
               "abort_details": 0, "connection": Connection}
