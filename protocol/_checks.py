"""Small validators shared by the codecs: each raises the module's error with a reason naming the field."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any

import orjson


def _no_constants(name: str) -> Any:
    # json accepts NaN/Infinity/-Infinity literals by default: refuse them at parse time.
    raise ValueError(f"non-finite number {name} is not allowed")


# One decoder and one compact encoder for every payload: json.loads and json.dumps given any option build a
# new (de)coder object per call, which cost more than the small payloads themselves.
_DECODER = json.JSONDecoder(parse_constant=_no_constants)
_COMPACT = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
_NUMBER = (int, float)


def _finite_numbers(obj: Any) -> bool:
    """No NaN or infinity anywhere in `obj` (orjson writes them as null where json refuses them)."""
    if isinstance(obj, float):
        return math.isfinite(obj)
    if isinstance(obj, dict):
        return all(_finite_numbers(v) for v in obj.values())
    if isinstance(obj, list | tuple):
        return all(_finite_numbers(v) for v in obj)
    return True


def dumps_compact(obj: Any) -> bytes:
    """Compact UTF-8 JSON of `obj` (ValueError on NaN or inf): the values `json.dumps(obj, separators=(",",
    ":"), allow_nan=False)` writes, in orjson's spelling when it takes obj (1e-5 for 1e-05, UTF-8 for \\u
    escapes: the same values on any parser), by json otherwise (an int beyond 64 bits, a numpy scalar, a
    key that is not a string)."""
    try:
        data = orjson.dumps(obj)
    except TypeError:  # (orjson.JSONEncodeError is one)
        return _COMPACT.encode(obj).encode("utf-8")
    if b"null" in data and not _finite_numbers(obj):  # orjson writes NaN and inf as null; json refuses them
        raise ValueError("Out of range float values are not JSON compliant")
    return data


def dump_checked(obj: dict[str, Any], max_bytes: int, err: type[Exception],
                 check: Callable[[dict[str, Any]], object]) -> bytes:
    """An encoder's `obj` (plain JSON types only: dicts, lists, str, int, float, bool, None) as compact UTF-8
    JSON, refused (`err`) as its decoder would refuse those bytes: the size limit, then `check`, the
    decoder's own checks, on `obj` itself. Parsing the bytes back would give `obj` again (JSON keeps a
    float's repr), so the verdict is the decoder's without the parse."""
    data = dumps_compact(obj)
    if len(data) > max_bytes:
        raise err(f"payload of {len(data)} bytes exceeds the limit of {max_bytes}")
    check(obj)
    return data


def load_json_object(data: bytes | bytearray | memoryview | str, max_bytes: int,
                     err: type[Exception]) -> dict[str, Any]:
    """Bytes -> dict, or raise `err` with the reason. Never returns a partly read object."""
    if isinstance(data, str):
        data = data.encode("utf-8")
    data = bytes(data)
    if len(data) > max_bytes:
        raise err(f"payload of {len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        obj = _DECODER.decode(data.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise err(f"payload is not UTF-8: {e}") from None
    except ValueError as e:  # JSONDecodeError is a ValueError, and so is _no_constants'
        raise err(f"payload is not valid JSON: {e}") from None
    if not isinstance(obj, dict):
        raise err(f"payload must be a JSON object, got {type(obj).__name__}")
    return obj


def exact_keys(obj: dict[str, Any], required: set[str], optional: set[str], err: type[Exception], what: str) -> None:
    missing = required - obj.keys()
    if missing:
        raise err(f"{what}: missing key(s) {sorted(missing)}")
    extra = obj.keys() - required - optional
    if extra:
        raise err(f"{what}: unexpected key(s) {sorted(extra)}")


def finite(obj: dict[str, Any], key: str, err: type[Exception], what: str, *, lo: float | None = None,
           hi: float | None = None, positive: bool = False) -> float:
    v = obj[key]
    if isinstance(v, bool) or not isinstance(v, _NUMBER):
        raise err(f"{what}.{key} must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise err(f"{what}.{key} must be finite, got {v!r}")
    if positive and v <= 0:
        raise err(f"{what}.{key} must be > 0, got {v}")
    if lo is not None and v < lo:
        raise err(f"{what}.{key} must be >= {lo}, got {v}")
    if hi is not None and v > hi:
        raise err(f"{what}.{key} must be <= {hi}, got {v}")
    return v


def vector(obj: dict[str, Any], key: str, n: int, err: type[Exception], what: str) -> tuple[float, ...]:
    v = obj[key]
    if not isinstance(v, list) or len(v) != n:
        raise err(f"{what}.{key} must be a list of {n} numbers, got {v!r}")
    out = []
    for k, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, _NUMBER) or not math.isfinite(float(x)):
            raise err(f"{what}.{key}[{k}] must be a finite number, got {x!r}")
        out.append(float(x))
    return tuple(out)


def integer(obj: dict[str, Any], key: str, err: type[Exception], what: str, *, lo: int | None = None,
            hi: int | None = None) -> int:
    v = obj[key]
    if isinstance(v, bool) or not isinstance(v, int):
        raise err(f"{what}.{key} must be an integer, got {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise err(f"{what}.{key} must be within [{lo}, {hi}], got {v}")
    return v


def boolean(obj: dict[str, Any], key: str, err: type[Exception], what: str) -> bool:
    v = obj[key]
    if not isinstance(v, bool):
        raise err(f"{what}.{key} must be true or false, got {v!r}")
    return v


def check_finite_out(value: float, name: str, err: type[Exception]) -> float:
    """For encoders: refuse to send what the decoder would refuse."""
    if isinstance(value, bool) or not isinstance(value, _NUMBER) or not math.isfinite(value):
        raise err(f"{name} must be a finite number, got {value!r}")
    return float(value)
