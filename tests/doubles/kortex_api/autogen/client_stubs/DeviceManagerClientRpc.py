from kortex_api.RouterClient import RouterClientSendOptions


class DeviceManagerClient:
    def __init__(self, router) -> None:
        self.router = router

    def ReadAllDevices(self, deviceId=0, options=RouterClientSendOptions()):
        return self.router._device().call(self.router.transport, options).read_all_devices()
