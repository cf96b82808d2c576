"""``genicam.genapi`` double: the exception classes (same names and hierarchy as genicam 1.6)."""


class GenericException(Exception):
    pass


def _exc(name: str) -> type:
    return type(name, (GenericException,), {"__module__": __name__})


InvalidArgumentException = _exc("InvalidArgumentException")
OutOfRangeException = _exc("OutOfRangeException")
PropertyException = _exc("PropertyException")
RuntimeException = _exc("RuntimeException")
LogicalErrorException = _exc("LogicalErrorException")
AccessException = _exc("AccessException")
TimeoutException = _exc("TimeoutException")
DynamicCastException = _exc("DynamicCastException")


class _Node:
    """One feature. ``value`` reads/writes through the device model; writes are logged there."""

    def __init__(self, nodemap: "NodeMap", name: str) -> None:
        object.__setattr__(self, "_nm", nodemap)
        object.__setattr__(self, "_name", name)

    @property
    def value(self):
        return self._nm._device.node_get(self._name)

    @value.setter
    def value(self, v) -> None:
        self._nm._device.node_set(self._name, v)

    def set_value(self, v) -> None:
        self.value = v

    def get_value(self):
        return self.value

    @property
    def symbolics(self) -> tuple:
        return tuple(self._nm._device.node_symbolics(self._name))

    def execute(self) -> None:
        self._nm._device.node_execute(self._name)

    def is_done(self) -> bool:
        return True

    def __repr__(self) -> str:
        return f"<node {self._name}>"


class NodeMap:
    """A remote device's feature tree: ``nm.TriggerMode.value = "On"``, ``nm.TriggerSoftware.execute()``.

    As in genicam's ``NodeMap``, an unknown feature name raises ``AttributeError`` (harvesters turns
    ``LogicalErrorException`` into it so ``hasattr`` works) and assigning to an attribute writes
    the node's value. ``_device`` (the model behind it) is not part of the real API.
    """

    def __init__(self, device) -> None:
        object.__setattr__(self, "_device", device)

    def get_node(self, name: str) -> _Node:
        if not self._device.has_node(name):
            raise LogicalErrorException(f"Node not existing (file 'NodeMap.cpp'): {name}")
        return _Node(self, name)

    def __getattr__(self, name: str) -> _Node:
        if name.startswith("_"):
            raise AttributeError(name)
        try:
            return self.get_node(name)
        except LogicalErrorException as e:
            raise AttributeError(name) from e

    def __setattr__(self, name: str, value) -> None:
        self.get_node(name).value = value
