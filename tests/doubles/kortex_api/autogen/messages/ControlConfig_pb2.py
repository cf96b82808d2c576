from kortex_api.autogen.messages._msg import Enum, Message, export

# api_python/doc/markdown/enums/ControlConfig/ControlMode.md
ControlMode = export(globals(), Enum("ControlMode", {
    "UNSPECIFIED_CONTROL_MODE": 0, "ANGULAR_JOYSTICK": 1, "CARTESIAN_JOYSTICK": 2, "ANGULAR_TRAJECTORY": 4,
    "CARTESIAN_TRAJECTORY": 5, "CARTESIAN_ADMITTANCE": 6, "JOINT_ADMITTANCE": 7, "NULL_SPACE_ADMITTANCE": 8,
    "FORCE_CONTROL": 10, "FORCE_CONTROL_MOTION_RESTRICTED": 11, "CARTESIAN_WAYPOINT_TRAJECTORY": 12, "IDLE": 13}))


class ControlModeInformation(Message):
    _fields = {"control_mode": 0}


class KinematicLimits(Message):
    _fields = {"control_mode": 0, "twist_linear": 0.0, "twist_angular": 0.0, "joint_speed_limits": [],
               "joint_acceleration_limits": []}
