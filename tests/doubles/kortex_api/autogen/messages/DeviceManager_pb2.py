from kortex_api.autogen.messages._msg import Message


class DeviceHandle(Message):
    _fields = {"device_type": 0, "device_identifier": 0, "order": 0}


class DeviceHandles(Message):
    _fields = {"device_handle": [DeviceHandle]}
