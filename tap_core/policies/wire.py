"""The openpi wire format: msgpack with numpy arrays, as `openpi_client.msgpack_numpy` writes it.

An array travels as a map `{b"__ndarray__": True, b"data": bytes, b"dtype": "<f4", b"shape":
[...]}`, a numpy scalar as `{b"__npgeneric__": True, b"data": value, b"dtype": ...}`. Nothing is
ever unpickled: object, void and complex dtypes are refused both ways, and what arrives is
bounded (its size, an array's rank and byte count, how deeply maps nest) before numpy sees it.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from tap_core.errors import TapError

MAX_MESSAGE = 64 * 2**20  # bytes in one message, either way
MAX_RANK = 8
DTYPE_KINDS = "biuf"  # bool, signed and unsigned integers, floats


class WireError(TapError, ValueError):
    """A message that is not the openpi format, or is outside its bounds."""


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in DTYPE_KINDS:
        raise WireError(f"arrays of dtype {obj.dtype} do not travel (only bool, ints, floats)")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(),
                b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise WireError(f"a {type(obj).__name__} does not travel in a message")


def _dtype(value: Any) -> np.dtype:
    text = value.decode() if isinstance(value, bytes) else value
    if not isinstance(text, str) or len(text) > 8:
        raise WireError(f"bad dtype {str(value)[:20]!r} in an array")
    try:
        dtype = np.dtype(text)
    except TypeError as err:
        raise WireError(f"bad dtype {text!r} in an array") from err
    if dtype.kind not in DTYPE_KINDS or dtype.hasobject:
        raise WireError(f"arrays of dtype {dtype} are refused (only bool, ints, floats)")
    return dtype


def _unpack_hook(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        data, shape = obj.get(b"data"), obj.get(b"shape")
        dtype = _dtype(obj.get(b"dtype"))
        if not isinstance(data, bytes) or not isinstance(shape, (list, tuple)) \
                or len(shape) > MAX_RANK \
                or not all(isinstance(n, int) and 0 <= n <= MAX_MESSAGE for n in shape):
            raise WireError("an array's data or shape is malformed")
        if int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(data):
            raise WireError(f"an array of shape {list(shape)} and dtype {dtype} does not hold "
                            f"{len(data)} bytes")
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()  # writable, its own
    if b"__npgeneric__" in obj:
        value = obj.get(b"data")
        if not isinstance(value, (bool, int, float)):
            raise WireError("a numpy scalar's value is malformed")
        return _dtype(obj.get(b"dtype")).type(value)
    return obj


def packb(obj: Any) -> bytes:
    """One message: `obj` (dicts, lists, str, numbers, numpy arrays) as openpi writes it."""
    data = msgpack.packb(obj, default=_pack_default)
    if len(data) > MAX_MESSAGE:
        raise WireError(f"a message of {len(data)} bytes is over {MAX_MESSAGE}")
    return data


def unpackb(data: Any) -> Any:
    """What one message holds; WireError when it is not bytes of the format or is too big."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"a message must be bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE:
        raise WireError(f"a message of {len(data)} bytes is over {MAX_MESSAGE}")
    try:
        return msgpack.unpackb(bytes(data), object_hook=_unpack_hook, strict_map_key=False)
    except WireError:
        raise
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError,
            msgpack.StackError, RecursionError) as err:
        raise WireError(f"not an openpi message: {type(err).__name__}: "
                        f"{str(err)[:120]}") from err
