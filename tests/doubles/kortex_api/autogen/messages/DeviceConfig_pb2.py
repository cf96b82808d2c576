from kortex_api.autogen.messages._msg import Message
from kortex_api.autogen.messages import Common_pb2 as _common

for _k, _v in _common.DeviceTypes.items():  # public import of Common, as in DeviceConfig.proto
    globals()[_k] = _v
DeviceTypes = _common.DeviceTypes


class FirmwareVersion(Message):
    _fields = {"firmware_version": 0}
