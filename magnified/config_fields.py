"""The building blocks of the config sections: a field with its help and range, and the checked Section."""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import field
from typing import Any

from magnified.errors import MagnifiedError


class ConfigError(MagnifiedError, ValueError):
    """A config file or override names an unknown key or holds a bad value."""


def option(default: Any, help: str, *, ge: float | None = None, gt: float | None = None, le: float | None = None,
           lt: float | None = None, choices: tuple[str, ...] | None = None) -> Any:
    """A dataclass field with a help string (shown by `describe`) and its allowed range or choices, which
    every section checks when it is made (`Section.__post_init__`)."""
    meta = {"help": help, "range": (ge, gt, le, lt), "choices": choices}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    return field(default=default, metadata=meta)


def _range_text(ge: float | None, gt: float | None, le: float | None, lt: float | None) -> str:
    parts = [f">= {ge}" if ge is not None else "", f"> {gt}" if gt is not None else "",
             f"<= {le}" if le is not None else "", f"< {lt}" if lt is not None else ""]
    return " and ".join(p for p in parts if p)


class Section:
    """A config section: on construction every field is checked against its range or choices; floats must be
    finite. Subclasses with cross-field rules add them in `check`."""

    def __post_init__(self) -> None:
        section = self.section_name()
        for f in dataclasses.fields(self):
            value, name = getattr(self, f.name), f"{section}.{f.name}"
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"{name} must be a finite number, not {value}")
            choices = f.metadata.get("choices")
            if choices is not None and value not in choices:
                raise ConfigError(f"{name} must be {' | '.join(choices)}, not {value!r}")
            ge, gt, le, lt = f.metadata.get("range", (None,) * 4)
            if isinstance(value, (int, float)) and not isinstance(value, bool) and not (
                    (ge is None or value >= ge) and (gt is None or value > gt)
                    and (le is None or value <= le) and (lt is None or value < lt)):
                raise ConfigError(f"{name} must be {_range_text(ge, gt, le, lt)}, not {value}")
        self.check()

    def check(self) -> None:
        """Rules across fields (none by default)."""

    @classmethod
    def section_name(cls) -> str:
        """The TOML section: the class name without "Config", lower case (SFTConfig -> sft)."""
        return cls.__name__.removesuffix("Config").lower()


def build_section(cls: type, values: dict, where: str) -> Any:
    """Build dataclass `cls` from a nested dict, rejecting unknown keys by full name."""
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in values.items():
        name = f"{where}{key}"
        if key not in known:
            raise ConfigError(f"unknown config key {name!r} (known: {', '.join(sorted(known))})")
        typ = hints[key]
        if dataclasses.is_dataclass(typ):
            if not isinstance(value, dict):
                raise ConfigError(f"config key {name!r} is a section, not a value")
            kwargs[key] = build_section(typ, value, f"{name}.")
        else:
            kwargs[key] = _coerce(typ, value, name)
    return cls(**kwargs)


def _coerce(typ: Any, value: Any, name: str) -> Any:
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    expected = {int: int, float: float, str: str, bool: bool, list: list, dict: dict}.get(typ)
    if expected is not None:
        ok = isinstance(value, expected) and not (expected is int and isinstance(value, bool))
        if not ok:
            raise ConfigError(f"config key {name!r} must be {expected.__name__}, got {value!r}")
    return value
