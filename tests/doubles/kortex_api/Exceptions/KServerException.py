from kortex_api.Exceptions.KException import KException


class KServerException(KException):
    """The robot answered with an error frame."""
