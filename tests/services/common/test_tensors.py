import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from rewind.api.v1 import types_pb2
from services.common.tensors import TensorError, decode_tensor, encode_tensor

DTYPES = [np.float32, np.float16, np.float64, np.uint8, np.int32, np.int64, np.bool_]


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_round_trip_every_dtype(dtype, data):
    arr = data.draw(
        hnp.arrays(
            dtype=dtype,
            shape=hnp.array_shapes(min_dims=0, max_dims=3, max_side=5),
            elements={"allow_nan": False, "allow_infinity": False} if np.dtype(dtype).kind == "f" else None,
        )
    )
    msg = encode_tensor(arr)
    wire = types_pb2.Tensor.FromString(msg.SerializeToString())
    out = decode_tensor(wire, dtype=dtype, shape=arr.shape)
    assert out.dtype == np.dtype(dtype)
    assert out.shape == arr.shape
    np.testing.assert_array_equal(out, arr)


def test_big_endian_input_travels_little_endian():
    arr = np.arange(6, dtype=">f4").reshape(2, 3)
    msg = encode_tensor(arr)
    assert msg.data == arr.astype("<f4").tobytes()
    np.testing.assert_array_equal(decode_tensor(msg, dtype=np.float32), arr)


def test_wildcard_shape_accepts_any_size_on_that_axis():
    msg = encode_tensor(np.zeros((7, 14), np.float32))
    assert decode_tensor(msg, shape=(None, 14)).shape == (7, 14)


def test_rejects_wrong_dtype():
    msg = encode_tensor(np.zeros(3, np.float64))
    with pytest.raises(TensorError, match=r"chunk: expected dtype float32, got float64"):
        decode_tensor(msg, name="chunk", dtype=np.float32)


def test_rejects_unspecified_dtype():
    msg = types_pb2.Tensor(shape=[1], data=b"\x00" * 4)
    with pytest.raises(TensorError, match="unspecified"):
        decode_tensor(msg)


def test_rejects_shape_mismatch():
    msg = encode_tensor(np.zeros((50, 7), np.float32))
    with pytest.raises(TensorError, match=r"expected shape \(50, 14\), got \(50, 7\)"):
        decode_tensor(msg, shape=(50, 14))
    with pytest.raises(TensorError, match="expected shape"):
        decode_tensor(msg, shape=(50, 7, 1))


def test_rejects_byte_length_mismatch():
    msg = encode_tensor(np.zeros((2, 2), np.float32))
    msg.data = msg.data[:-1]
    with pytest.raises(TensorError, match="needs 16 bytes, got 15"):
        decode_tensor(msg)


def test_rejects_negative_dimension():
    msg = types_pb2.Tensor(dtype=types_pb2.DATA_TYPE_FLOAT32, shape=[-1], data=b"")
    with pytest.raises(TensorError, match="negative"):
        decode_tensor(msg)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_rejects_non_finite(bad):
    arr = np.ones(4, np.float32)
    arr[2] = bad
    with pytest.raises(TensorError, match="NaN or Inf"):
        decode_tensor(encode_tensor(arr), name="feature")
    # Allowed when the receiver opts in (e.g. a threshold that is legitimately +inf).
    assert decode_tensor(encode_tensor(arr), allow_nonfinite=True).shape == (4,)


@pytest.mark.filterwarnings("error::RuntimeWarning")  # no overflow warning in the server log
def test_large_finite_values_whose_sum_overflows_are_accepted():
    # The finiteness check's fast path sums the tensor; an overflowing sum of finite values
    # must fall back to the element-wise check, not reject the tensor.
    for arr in (np.full(8, 60000.0, np.float16), np.full(4, 3e38, np.float32), np.full(2, 1e308)):
        np.testing.assert_array_equal(decode_tensor(encode_tensor(arr)), arr)
    bad = np.full(8, 60000.0, np.float16)
    bad[3] = np.inf
    with pytest.raises(TensorError, match="NaN or Inf"):
        decode_tensor(encode_tensor(bad))


def test_rejects_oversize_before_allocating():
    # The shape claims 4 GB; the check must fire on the claim, not after reading the bytes.
    msg = types_pb2.Tensor(dtype=types_pb2.DATA_TYPE_FLOAT32, shape=[1 << 30], data=b"")
    with pytest.raises(TensorError, match="exceeds the limit"):
        decode_tensor(msg, max_bytes=1024)


def test_unsupported_dtype_is_a_clear_error():
    with pytest.raises(TensorError, match="no wire representation"):
        encode_tensor(np.zeros(2, np.complex64))


def test_decoded_array_is_read_only():
    out = decode_tensor(encode_tensor(np.zeros(3, np.float32)))
    with pytest.raises(ValueError, match="read-only"):
        out[0] = 1.0


@pytest.mark.parametrize(
    "dims", [(0, 2**62), (0, 2**31, 2**31), (0,) * 40, (2**40, 0, 2**40)], ids=["huge", "two", "ndim", "mid"]
)
def test_empty_tensors_with_absurd_dims_are_a_tensor_error(dims):
    # No data, so the byte count is 0, but numpy cannot describe the shape: a TensorError, not
    # numpy's ValueError (which a service would answer INTERNAL).
    msg = types_pb2.Tensor(dtype=types_pb2.DATA_TYPE_FLOAT32, shape=list(dims), data=b"")
    with pytest.raises(TensorError):
        decode_tensor(msg)
    assert decode_tensor(types_pb2.Tensor(dtype=types_pb2.DATA_TYPE_FLOAT32, shape=[0, 7])).shape == (0, 7)
