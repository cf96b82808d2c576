from kortex_api._device import Link


class UDPTransport(Link):
    """UDP link to the robot (port 10001, for BaseCyclic at 1 kHz)."""

    kind = "udp"
