"""The TOML reading the preset modules share: finding a shipped file or a path, reading it, and
checking a table's keys, types, ranges and names (one-line errors naming the file and field)."""

from __future__ import annotations

import datetime
import re
import tomllib
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

from libero_ivra.errors import UserError, did_you_mean, shorten

#: Bounds of the protocol values, so that a value no run can use is refused when the spec is built
#: rather than inside every simulator worker. The reference protocols render 224-256 px, settle for
#: 5-10 steps and stop after at most 520 policy steps; seeds are NumPy's (``np.random.seed``).
MAX_IMAGE_SIZE = 1024
MAX_WAIT_STEPS = 1000
MAX_STEPS = 10_000
MAX_SEED = 2**32 - 1

def check_range(value: int, low: int, high: int, what: str) -> int:
    """``value`` if it is an integer in ``[low, high]``, else a ValueError naming ``what``."""
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise ValueError(f"{what} must be an integer from {low} to {high}, got {value!r}")
    return value


def package_files(kind: str) -> dict[str, Any]:
    root = resources.files("libero_ivra.presets").joinpath(kind)
    return {p.name.removesuffix(".toml"): p for p in root.iterdir() if p.name.endswith(".toml")}


def read_toml(source: Any, what: str) -> dict[str, Any]:
    """A TOML file as data; a date or time anywhere in it is refused (no setting takes one, and a
    preset's values are hashed as JSON)."""
    try:
        data = tomllib.loads(source.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{what} {source} is not valid TOML: {e}") from None
    except UnicodeDecodeError:
        raise UserError(f"{what} {source} is not a UTF-8 text file") from None
    except OSError as e:
        raise UserError(f"cannot read {what} {source}: {e.strerror}") from None
    dated = _first_date(data, "")
    if dated:
        raise UserError(f"{what} {source}: {dated[0]} is a TOML date or time ({dated[1]}); no setting takes one")
    return data


def _first_date(value: Any, key: str) -> tuple[str, str] | None:
    """The dotted key and text of the first date, time or datetime in ``value``, or None."""
    if isinstance(value, datetime.date | datetime.time):
        return key, value.isoformat()
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for k, v in items:
        found = _first_date(v, f"{key}.{k}" if key else str(k))
        if found:
            return found
    return None


def resolve(name_or_path: str, kind: str, what: str, order: Callable[[str], Any]) -> tuple[str, dict[str, Any]]:
    path = Path(name_or_path)
    try:
        is_file = path.is_file()
    except OSError as e:  # e.g. a name longer than the file system allows
        raise UserError(f"{what} {shorten(name_or_path)!r} is neither a known {what} nor a file: {e.strerror}") from None
    if name_or_path.endswith(".toml") or is_file:
        if not is_file:
            raise UserError(f"{what} file not found: {shorten(name_or_path)}")
        return path.stem, read_toml(path, what)
    files = package_files(kind)
    if name_or_path not in files:
        raise UserError(f"unknown {what} {shorten(name_or_path)!r}{did_you_mean(name_or_path, files)}; known: "
                        f"{', '.join(sorted(files, key=order))}")
    return name_or_path, read_toml(files[name_or_path], what)


def check_keys(d: dict[str, Any], known: Any, what: str) -> None:
    """Refuse keys a table does not define (a misspelt key would otherwise be ignored silently)."""
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise UserError(f"{what}: unknown keys {', '.join(unknown)} (known: {', '.join(sorted(known))})")


#: A name that becomes part of file paths (run names, video folders): letters, digits, ``_ . + -``,
#: short enough that a run name built from a suite and a model name fits a file name.
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")


def check_name(value: Any, what: str) -> str:
    """A name safe to use in a path component (no separators, no ``..``, at most 64 characters), else a UserError."""
    if not isinstance(value, str) or not _NAME.fullmatch(value) or ".." in value:
        shown = shorten(value) if isinstance(value, str) else value
        raise UserError(f"{what} must be letters, digits and _ . + - (at most 64, no path separators), got {shown!r}")
    return value


def typed(d: dict[str, Any], key: str, kind: type, what: str, default: Any = None, minimum: int | None = None) -> Any:
    """``d[key]`` checked to be of ``kind`` (an int is never a bool or a float); ``default`` when absent.

    Without a default the field is required."""
    if key not in d:
        if default is None:
            raise UserError(f"{what} lacks the field {key!r}")
        return default
    v = d[key]
    if not isinstance(v, kind) or (kind is int and isinstance(v, bool)):
        raise UserError(f"{what}: {key!r} must be {'an integer' if kind is int else f'a {kind.__name__}'}, got {v!r}")
    if minimum is not None and v < minimum:
        raise UserError(f"{what}: {key!r} must be at least {minimum}, got {v!r}")
    return v
