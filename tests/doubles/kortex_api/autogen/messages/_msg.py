"""Plain-Python stand-ins for protobuf messages and enums (only what the double needs)."""

from __future__ import annotations

import copy


class Enum:
    def __init__(self, name: str, values: dict[str, int]) -> None:
        self._name = name
        self._by_name = dict(values)
        self._by_value: dict[int, str] = {}
        for k, v in values.items():  # allow_alias: Name() gives the first name declared for a number
            self._by_value.setdefault(v, k)

    def Name(self, value: int) -> str:
        try:
            return self._by_value[int(value)]
        except KeyError:
            raise ValueError(f"Enum {self._name} has no name defined for value {value!r}") from None

    def Value(self, name: str) -> int:
        return self._by_name[name]

    def items(self):
        return self._by_name.items()


def export(module_globals: dict, enum: Enum) -> Enum:
    """protobuf puts top-level enum values in the module namespace too (Base_pb2.ACTION_END)."""
    for k, v in enum.items():
        module_globals[k] = v
    return enum


class Repeated(list):
    def __init__(self, factory=None, items=()) -> None:
        super().__init__(items)
        self._factory = factory

    def add(self):
        item = self._factory()
        self.append(item)
        return item


class Message:
    """Fields: ``_fields = {"name": default}``; a default that is a class makes a sub-message,
    ``[cls]`` / ``[]`` a repeated field of messages / scalars."""

    _fields: dict = {}

    def __init__(self, **kw) -> None:
        for name, default in self._fields.items():
            if isinstance(default, list):
                setattr(self, name, Repeated(default[0] if default else None))
            elif isinstance(default, type):
                setattr(self, name, default())
            else:
                setattr(self, name, default)
        for k, v in kw.items():
            if k not in self._fields:
                raise AttributeError(f"{type(self).__name__} has no field {k!r}")
            if isinstance(self._fields[k], list):
                getattr(self, k).extend(v)
            else:
                setattr(self, k, v)

    def __setattr__(self, name, value) -> None:
        if name not in type(self)._fields and not name.startswith("_"):
            raise AttributeError(f"{type(self).__name__} has no field {name!r}")
        object.__setattr__(self, name, value)

    def CopyFrom(self, other) -> None:
        for name in self._fields:
            object.__setattr__(self, name, copy.deepcopy(getattr(other, name)))

    def HasField(self, name: str) -> bool:
        return getattr(self, name) != type(self)._fields[name]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(f'{k}={getattr(self, k)!r}' for k in self._fields)})"
