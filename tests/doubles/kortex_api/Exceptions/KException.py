class KException(Exception):
    """Base of the Kortex API exceptions: an error code and a sub-error code (Errors_pb2)."""

    def __init__(self, error_code: int = 0, error_sub_code: int = 0, description: str = "") -> None:
        self._code = int(error_code)
        self._sub = int(error_sub_code)
        self._description = description
        super().__init__(description)

    def get_error_code(self) -> int:
        return self._code

    def get_error_sub_code(self) -> int:
        return self._sub

    def get_error_description(self) -> str:
        return self._description

    def __str__(self) -> str:
        from kortex_api.autogen.messages import Errors_pb2

        return (f"Server error name={Errors_pb2.ErrorCodes.Name(self._code)}, "
                f"sub name={Errors_pb2.SubErrorCodes.Name(self._sub)} => {self._description}")
