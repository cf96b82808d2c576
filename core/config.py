"""Config files: TOML validated by pydantic at the edge.

Every device keeps its config model beside its implementation (lerobot style); this module only
loads files and turns pydantic's errors into one message that names the field path, the value and
what is allowed, e.g. ``config.toml: arm.speed_scale = 3.0: Input should be less than or equal to 1``.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from woundscan.core.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


class StrictModel(BaseModel):
    """Base for every config section: unknown keys are errors (a typo must not be silently ignored)."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


def format_validation_error(err: ValidationError, source: str) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        value = e.get("input")
        shown = repr(value)
        if len(shown) > 60:
            shown = shown[:57] + "..."
        if e["type"] == "extra_forbidden":
            lines.append(f"{source}: {loc}: unknown setting (allowed keys are the documented ones; typo?)")
        elif e["type"] == "missing":
            lines.append(f"{source}: {loc}: required setting is missing")
        else:
            lines.append(f"{source}: {loc} = {shown}: {e['msg']}")
    return "\n".join(lines)


def validate(model: type[M], data: dict[str, Any], source: str = "config") -> M:
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, source)) from None


def load_toml(model: type[M], path: str | Path) -> M:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file does not exist") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read config file: {e.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    return validate(model, data, str(p))
