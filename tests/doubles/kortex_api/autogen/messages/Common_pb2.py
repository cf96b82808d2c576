from kortex_api.autogen.messages._msg import Enum, Message, export

ArmState = export(globals(), Enum("ArmState", {
    "ARMSTATE_UNSPECIFIED": 0, "ARMSTATE_BASE_INITIALIZATION": 1, "ARMSTATE_IDLE": 2,
    "ARMSTATE_INITIALIZATION": 3, "ARMSTATE_IN_FAULT": 4, "ARMSTATE_MAINTENANCE": 5,
    "ARMSTATE_SERVOING_LOW_LEVEL": 6, "ARMSTATE_SERVOING_READY": 7, "ARMSTATE_SERVOING_PLAYING_SEQUENCE": 8,
    "ARMSTATE_SERVOING_MANUALLY_CONTROLLED": 9, "ARMSTATE_BRAKE_RELEASING": 10, "ARMSTATE_RESERVED": 255}))

DeviceTypes = export(globals(), Enum("DeviceTypes", {
    "UNSPECIFIED_DEVICE_TYPE": 0, "BASE": 1, "VISION": 2, "BIG_ACTUATOR": 3, "SMALL_ACTUATOR": 4,
    "INTERCONNECT": 5, "GRIPPER": 6, "MEDIUM_ACTUATOR": 7, "XBIG_ACTUATOR": 8}))

NotificationType = export(globals(), Enum("NotificationType", {
    "NOTIFICATION_TYPE_UNSPECIFIED": 0, "NOTIFICATION_TYPE_EVENT": 1, "NOTIFICATION_TYPE_TIMER": 2,
    "NOTIFICATION_TYPE_THRESHOLD": 3}))


class NotificationOptions(Message):
    _fields = {"type": 0, "rate_m_sec": 0, "threshold_value": 0.0}


class NotificationHandle(Message):
    _fields = {"identifier": 0}


class Timestamp(Message):
    _fields = {"sec": 0, "usec": 0}


class Connection(Message):
    _fields = {"user_handle": 0, "connection_information": "", "connection_identifier": 0}


class Empty(Message):
    _fields = {}
