from kortex_api.Exceptions.KException import KException


class KClientException(KException):
    """The API failed on the client side (e.g. a call timed out, no connection)."""
