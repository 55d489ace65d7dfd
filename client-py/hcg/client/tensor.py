"""Typed tensors on the wire: raw little-endian bytes + dtype + shape, decoded with
``numpy.frombuffer`` (no per-element copies). Decoded arrays are read-only views of the reply;
``.copy()`` one you want to write to."""

from __future__ import annotations

import numpy as np

from hcg.v1 import sim_pb2 as pb

_TO_NUMPY = {
    pb.DTYPE_FLOAT32: np.dtype("<f4"),
    pb.DTYPE_FLOAT64: np.dtype("<f8"),
    pb.DTYPE_UINT8: np.dtype("u1"),
    pb.DTYPE_INT32: np.dtype("<i4"),
    pb.DTYPE_UINT32: np.dtype("<u4"),
    pb.DTYPE_UINT64: np.dtype("<u8"),
    pb.DTYPE_BOOL: np.dtype("?"),
    pb.DTYPE_UINT16: np.dtype("<u2"),
}
_FROM_NUMPY = {v: k for k, v in _TO_NUMPY.items()}


def decode(t: pb.Tensor) -> np.ndarray:
    """A read-only array over the tensor's bytes."""
    try:
        dtype = _TO_NUMPY[t.dtype]
    except KeyError:
        raise ValueError(f"tensor with unknown dtype {t.dtype}") from None
    shape = tuple(t.shape)
    arr = np.frombuffer(t.data, dtype=dtype)
    if arr.size != int(np.prod(shape, dtype=np.int64)):
        raise ValueError(f"tensor of shape {shape} holds {arr.size} elements")
    return arr.reshape(shape)


def encode(arr: np.ndarray, dtype: str | np.dtype) -> pb.Tensor:
    """A tensor of ``arr`` converted to ``dtype`` (little-endian, C order)."""
    want = np.dtype(dtype).newbyteorder("<") if np.dtype(dtype).itemsize > 1 else np.dtype(dtype)
    a = np.ascontiguousarray(arr, dtype=want)
    return pb.Tensor(dtype=_FROM_NUMPY[want], shape=a.shape, data=a.tobytes())
