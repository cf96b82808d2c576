from kortex_api.RouterClient import RouterClientSendOptions


class DeviceConfigClient:
    def __init__(self, router) -> None:
        self.router = router

    def GetFirmwareVersion(self, deviceId=0, options=RouterClientSendOptions()):
        return self.router._device().call(self.router.transport, options).get_firmware_version()
