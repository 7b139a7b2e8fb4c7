"""Configuration: TOML sections into the stages' typed parameter dataclasses.

Each section of the file maps to one frozen dataclass declared next to the stage that
uses it (see :mod:`companion.params`). An unknown section or key, a wrong type, a value
out of range or a list of the wrong shape raises :class:`ConfigError` whose message
names the key, the value and what is allowed; the command line turns it into exit 2.
"""

from __future__ import annotations

import dataclasses
import importlib
import tomllib
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# section name -> "module:Class"; imported lazily so that each stage owns its parameters.
SECTIONS: dict[str, str] = {
    "camera": "companion.vision.camera:CameraParams",
    "lasers": "companion.vision.camera:LaserParams",
    "supervisor": "companion.vision.supervisor:SupervisorParams",
    "line": "companion.vision.line_geometry:LineParams",
    "rate": "companion.vision.line_rate:RateParams",
    "altimeter": "companion.vision.laser_triangulation:AltimeterParams",
    "tokens": "companion.vision.interest_areas:TokenParams",
    "motion": "companion.vision.token_motion:MotionParams",
    "fusion": "companion.fusion:FusionParams",
    "mavlink": "mavlink_bridge.config:MavlinkParams",
    "service": "companion.runtime.service_params:ServiceParams",
    "web": "companion.web.params:WebParams",
    "follow": "companion.follow.params:FollowParams",
}


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names the key."""


def section_class(name: str) -> type:
    module, cls = SECTIONS[name].split(":")
    return getattr(importlib.import_module(module), cls)


@dataclass(frozen=True)
class Config:
    camera: Any
    lasers: Any
    supervisor: Any
    line: Any
    rate: Any
    altimeter: Any
    tokens: Any
    motion: Any
    fusion: Any
    mavlink: Any
    service: Any
    web: Any
    follow: Any

    def replace(self, section: str, **changes: Any) -> Config:
        """A copy with some keys of one section changed (validated like the file)."""
        current = dataclasses.asdict(getattr(self, section))
        current.update(changes)
        return dataclasses.replace(self, **{section: build_section(section, current)})


def load_config(path: str | Path | None = None) -> Config:
    """Read a TOML file (or nothing, for all defaults) into a validated Config."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {p}: not found") from None
        except OSError as e:
            raise ConfigError(f"config file {p}: cannot be read ({e.strerror})") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config file {p}: not valid TOML ({e})") from None
        except UnicodeDecodeError:
            raise ConfigError(f"config file {p}: not UTF-8 text") from None
    return config_from_dict(data)


# keys an older release read, and what took their place
RETIRED_KEYS = {
    ("fusion", "jerk_noise_mps3"): "the quiet model is constant-jerk now: set "
    "snap_noise_mps4 instead (white snap, m/s^4 per sqrt(s); 0.3 by default)",
}


def config_from_dict(data: dict[str, Any]) -> Config:
    for name, value in data.items():
        if name not in SECTIONS:
            raise ConfigError(f"[{name}]: unknown section; allowed: {', '.join(SECTIONS)}")
        if not isinstance(value, dict):
            raise ConfigError(f"{name}: must be a [{name}] table, got {value!r}")
    return Config(**{name: build_section(name, data.get(name, {})) for name in SECTIONS})


def build_section(name: str, values: dict[str, Any]) -> Any:
    cls = section_class(name)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    for key in values:
        if (name, key) in RETIRED_KEYS:
            raise ConfigError(f"{name}.{key}: no longer a key; {RETIRED_KEYS[name, key]}")
        if key not in fields:
            raise ConfigError(
                f"{name}.{key}: unknown key; allowed: {', '.join(sorted(fields))}"
            )
    kwargs = {
        key: _check(f"{name}.{key}", values[key], hints[key], fields[key].metadata)
        for key in values
    }
    try:
        return cls(**kwargs)
    except ValueError as e:  # cross-key checks in __post_init__
        text = str(e)
        raise ConfigError(text if text.startswith(f"[{name}]") else f"[{name}] {text}") from None


def _check(key: str, value: Any, hint: Any, meta: typing.Mapping[str, Any]) -> Any:
    if typing.get_origin(hint) is list:
        return _check_list(key, value, hint, meta)
    return _check_element(key, value, hint, meta)


def _check_element(key: str, value: Any, hint: Any, meta: typing.Mapping[str, Any]) -> Any:
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    value = _check_scalar(key, value, hint)
    if choices is not None and value not in choices:
        raise ConfigError(f"{key} = {value!r}: must be one of {', '.join(map(repr, choices))}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{key} = {value!r}: out of range, allowed {_range(lo, hi)}")
    return value


def _check_list(key: str, value: Any, hint: Any, meta: typing.Mapping[str, Any]) -> list:
    shape = meta.get("shape")
    leaf = hint
    depth = 0
    while typing.get_origin(leaf) is list:
        leaf = typing.get_args(leaf)[0]
        depth += 1
    got = _shape_of(value, depth)
    if got is None:
        raise ConfigError(f"{key} = {value!r}: must be a {'list of ' * depth}{leaf.__name__}")
    if shape is not None and tuple(got) != tuple(shape):
        raise ConfigError(
            f"{key} = {value!r}: must have shape {list(shape)}, got {list(got)}"
        )

    def walk(v: Any, d: int) -> Any:
        if d == 0:
            return _check_element(f"{key} element", v, leaf, meta)
        return [walk(e, d - 1) for e in v]

    return walk(value, depth)


def _shape_of(v: Any, depth: int) -> list[int] | None:
    """Shape of a regular nested list of the given depth, None if ragged or not a list."""
    if depth == 0:
        return None if isinstance(v, (list, dict)) else []
    if not isinstance(v, list):
        return None
    inner = [_shape_of(e, depth - 1) for e in v]
    if any(s is None or s != inner[0] for s in inner):
        return None
    return [len(v)] + (inner[0] if inner else [0] * (depth - 1))


def _check_scalar(key: str, value: Any, hint: Any) -> Any:
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r}: must be true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} = {value!r}: must be an integer")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} = {value!r}: must be a number")
        if value != value or value in (float("inf"), float("-inf")):
            raise ConfigError(f"{key} = {value!r}: must be a finite number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r}: must be a string")
        return value
    raise ConfigError(f"{key}: unsupported type {hint}")


def _range(lo: Any, hi: Any) -> str:
    if lo is not None and hi is not None:
        return f"{lo} to {hi}"
    return f">= {lo}" if lo is not None else f"<= {hi}"


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(e) for e in v) + "]"
    return str(v)


def dump_toml(config: Config, comments: bool = True) -> str:
    """The configuration as TOML; with ``comments``, each key's help and range."""
    out: list[str] = []
    for name in SECTIONS:
        section = getattr(config, name)
        out.append(f"[{name}]")
        for f in dataclasses.fields(section):
            line = f"{f.name} = {_toml_value(getattr(section, f.name))}"
            if comments:
                meta = f.metadata
                allowed = ""
                if meta.get("choices"):
                    allowed = f" (one of {', '.join(map(str, meta['choices']))})"
                elif meta.get("lo") is not None or meta.get("hi") is not None:
                    allowed = f" ({_range(meta.get('lo'), meta.get('hi'))})"
                out.append(f"# {meta.get('help', '')}{allowed}")
            out.append(line)
        out.append("")
    return "\n".join(out)
