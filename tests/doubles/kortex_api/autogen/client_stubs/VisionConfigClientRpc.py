from kortex_api.RouterClient import RouterClientSendOptions


class VisionConfigClient:
    def __init__(self, router) -> None:
        self.router = router

    def GetIntrinsicParameters(self, sensoridentifier, deviceId=0, options=RouterClientSendOptions()):
        return self.router._device().call(self.router.transport, options).get_intrinsics(sensoridentifier, deviceId)

    def GetExtrinsicParameters(self, deviceId=0, options=RouterClientSendOptions()):
        return self.router._device().call(self.router.transport, options).get_extrinsics(deviceId)
