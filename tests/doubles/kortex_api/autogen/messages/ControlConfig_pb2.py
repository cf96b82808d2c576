from kortex_api.autogen.messages._msg import Message


class KinematicLimits(Message):
    _fields = {"control_mode": 0, "twist_linear": 0.0, "twist_angular": 0.0, "joint_speed_limits": [],
               "joint_acceleration_limits": []}
