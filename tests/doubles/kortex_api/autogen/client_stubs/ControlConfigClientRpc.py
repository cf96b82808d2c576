from kortex_api.RouterClient import RouterClientSendOptions


class ControlConfigClient:
    def __init__(self, router) -> None:
        self.router = router

    def GetKinematicHardLimits(self, deviceId=0, options=RouterClientSendOptions()):
        return self.router._device().call(self.router.transport, options).get_kinematic_hard_limits()

    def GetKinematicSoftLimits(self, controlmodeinformation, deviceId=0, options=RouterClientSendOptions()):
        return self.router._device().call(self.router.transport, options).get_kinematic_soft_limits(
            controlmodeinformation)
