"""Tensor codec for the wire: dtype + shape + raw little-endian bytes, validated before use.

Torch- and grpc-free so that edge clients can use it too. Decoding never trusts the sender:
the dtype, the shape (against an expected shape with ``None`` wildcards), the byte length, the
total size and finiteness are checked, and a precise ``TensorError`` says what was wrong.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from rewind.api.v1 import types_pb2

# Wire dtype <-> numpy dtype, always little-endian on the wire.
_TO_NUMPY: dict[int, np.dtype[np.generic]] = {
    types_pb2.DATA_TYPE_FLOAT32: np.dtype("<f4"),
    types_pb2.DATA_TYPE_FLOAT16: np.dtype("<f2"),
    types_pb2.DATA_TYPE_FLOAT64: np.dtype("<f8"),
    types_pb2.DATA_TYPE_UINT8: np.dtype("u1"),
    types_pb2.DATA_TYPE_INT32: np.dtype("<i4"),
    types_pb2.DATA_TYPE_INT64: np.dtype("<i8"),
    types_pb2.DATA_TYPE_BOOL: np.dtype("?"),
}
_FROM_NUMPY: dict[str, int] = {dt.str.lstrip("<|="): wire for wire, dt in _TO_NUMPY.items()}

DEFAULT_MAX_BYTES = 16 * 1024 * 1024
_MAX_NDIM = 32  # numpy's limit on older releases; no tensor of this API has more than 4

ShapeSpec = Sequence[int | None]


class TensorError(ValueError):
    """A tensor on the wire is malformed or does not match what the receiver expects."""


_WIRE: dict[np.dtype[np.generic], int] = {}  # wire_dtype's answers, by the array's own dtype


def wire_dtype(dtype: npt.DTypeLike) -> int:
    """The ``DataType`` enum value for a numpy dtype; raises TensorError if it has none."""
    key = np.dtype(dtype).newbyteorder("<").str.lstrip("<|=")
    try:
        return _FROM_NUMPY[key]
    except KeyError:
        raise TensorError(f"dtype {np.dtype(dtype)} has no wire representation") from None


def numpy_dtype(wire: int) -> np.dtype[np.generic]:
    try:
        return _TO_NUMPY[wire]
    except KeyError:
        raise TensorError(f"unknown or unspecified tensor dtype enum value {wire}") from None


def encode_tensor(array: npt.ArrayLike, out: types_pb2.Tensor | None = None) -> types_pb2.Tensor:
    """Encode an array (any supported dtype) as a Tensor message, filling ``out`` if given."""
    arr = np.asarray(array)
    wire = _WIRE.get(arr.dtype)
    if wire is None:  # once per dtype: every decision encodes its action (hot path)
        wire = _WIRE[arr.dtype] = wire_dtype(arr.dtype)
    little = arr.astype(_TO_NUMPY[wire], copy=False)
    msg = types_pb2.Tensor() if out is None else out
    msg.dtype = wire  # type: ignore[assignment]
    if msg.shape:
        del msg.shape[:]
    msg.shape.extend(little.shape)
    msg.data = little.tobytes()  # C order whatever the array's layout
    return msg


_LITTLE: dict[object, np.dtype[np.generic]] = {}


def _little(dtype: npt.DTypeLike) -> np.dtype[np.generic]:
    """``np.dtype(dtype)`` in little-endian order, memoized (it runs on every decode)."""
    try:
        return _LITTLE[dtype]
    except (KeyError, TypeError):  # TypeError: an unhashable dtype-like, e.g. a list
        little = np.dtype(dtype).newbyteorder("<")
        try:
            if len(_LITTLE) < 64:
                _LITTLE[dtype] = little
        except TypeError:
            pass
        return little


def decode_tensor(
    msg: types_pb2.Tensor,
    *,
    name: str = "tensor",
    dtype: npt.DTypeLike | None = None,
    shape: ShapeSpec | None = None,
    max_bytes: int = DEFAULT_MAX_BYTES,
    allow_nonfinite: bool = False,
) -> npt.NDArray[np.generic]:
    """Decode and validate a Tensor message; returns a read-only view on the message bytes.

    name: used in error messages ("chunk", "observation.state", ...).
    dtype: the dtype the receiver requires (None: any supported dtype).
    shape: the required shape; ``None`` entries accept any size along that axis.
    max_bytes: upper bound on the payload, checked before anything is allocated.
    allow_nonfinite: floating tensors must be finite unless this is set.

    Every safety control step decodes three of these, so the checks avoid per-call allocations
    and generator expressions where a plain comparison does.
    """
    got = numpy_dtype(msg.dtype)
    if dtype is not None and got != _little(dtype):
        raise TensorError(f"{name}: expected dtype {np.dtype(dtype).name}, got {got.name}")
    dims = tuple(msg.shape)
    if dims and min(dims) < 0:
        raise TensorError(f"{name}: negative dimension in shape {dims}")
    if len(dims) > _MAX_NDIM:
        raise TensorError(f"{name}: {len(dims)} dimensions, at most {_MAX_NDIM} are supported")
    if shape is not None:
        ok = len(dims) == len(shape)
        if ok:
            for w, d in zip(shape, dims, strict=True):
                if w is not None and w != d:
                    ok = False
                    break
        if not ok:
            want_s = "(" + ", ".join("*" if w is None else str(w) for w in shape) + ")"
            raise TensorError(f"{name}: expected shape {want_s}, got {dims}")
    nbytes = math.prod(dims) * got.itemsize
    if nbytes > max_bytes:
        raise TensorError(f"{name}: {nbytes} bytes exceeds the limit of {max_bytes}")
    # An empty tensor may still claim absurd dimensions, e.g. (0, 2**62): numpy cannot even
    # describe it. Bound the product of the non-zero dimensions as if they held data.
    if not nbytes and dims and math.prod(d for d in dims if d) * got.itemsize > max_bytes:
        raise TensorError(f"{name}: shape {dims} is too large (over {max_bytes} bytes if it held data)")
    if len(msg.data) != nbytes:
        raise TensorError(f"{name}: shape {dims} of {got.name} needs {nbytes} bytes, got {len(msg.data)}")
    arr = np.frombuffer(msg.data, dtype=got).reshape(dims)
    # A finite sum proves every element finite (NaN and Inf propagate). Summed in float64, a
    # float16/float32 tensor within max_bytes cannot overflow, so a non-finite sum means a
    # non-finite element; float64 tensors (whose sum could overflow) take the element-wise check.
    if (
        not allow_nonfinite
        and got.kind == "f"
        and (got.itemsize == 8 or not math.isfinite(float(np.add.reduce(arr, axis=None, dtype=np.float64))))
        and not np.isfinite(arr).all()
    ):
        raise TensorError(f"{name}: contains NaN or Inf")
    return arr
