class RouterClientSendOptions:
    def __init__(self) -> None:
        self.andForget = False
        self.delay_ms = 0
        self.timeout_ms = 10000


class RouterClient:
    def __init__(self, transport, errorCallback=None) -> None:
        self.transport = transport
        self.errorCallback = errorCallback

    @staticmethod
    def basicErrorCallback(exception) -> None:
        print("Callback error,", exception)

    def _device(self):
        return self.transport._require()
