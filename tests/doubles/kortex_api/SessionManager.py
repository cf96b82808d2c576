from kortex_api.RouterClient import RouterClientSendOptions


class SessionManager:
    def __init__(self, router) -> None:
        self.router = router
        self._session = None

    def CreateSession(self, createSessionInfo, deviceId=0, options=RouterClientSendOptions()):
        self._session = self.router._device().create_session(createSessionInfo, self.router.transport)
        return self._session

    def CloseSession(self, options=RouterClientSendOptions()):
        if self._session is not None:
            self.router._device().close_session(self._session)
            self._session = None
