from kortex_api.RouterClient import RouterClientSendOptions


class BaseCyclicClient:
    def __init__(self, router) -> None:
        self.router = router

    def RefreshFeedback(self, deviceId=0, options=RouterClientSendOptions()):
        return self.router._device().call(self.router.transport, options).refresh_feedback()
