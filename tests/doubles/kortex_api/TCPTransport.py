from kortex_api._device import Link


class TCPTransport(Link):
    """TCP link to the robot (port 10000)."""

    kind = "tcp"
