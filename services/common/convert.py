"""Domain <-> protobuf for what more than one service (and the clients) exchange: the policy spec
and the observation. Decoding validates against the policy's spec and raises `ConversionError`
(a ValueError) with a precise message; nothing here trusts the sender.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from types import MappingProxyType

import numpy as np
import numpy.typing as npt

from rewind.api.v1 import inference_service_pb2 as inf_pb2
from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import types_pb2
from rewind.observation import Observation
from rewind.policies.base import CameraSpec, PolicyKind, PolicySpec
from services.common.tensors import TensorError, decode_tensor, encode_tensor

_KIND_TO_PROTO = {
    PolicyKind.ACT_CVAE: inf_pb2.POLICY_KIND_ACT_CVAE,
    PolicyKind.ACT_FLOW: inf_pb2.POLICY_KIND_ACT_FLOW,
}
_KIND_FROM_PROTO = {v: k for k, v in _KIND_TO_PROTO.items()}
ACCEPTED_ENCODINGS = (
    types_pb2.IMAGE_ENCODING_RAW_RGB8,
    types_pb2.IMAGE_ENCODING_PNG,
    types_pb2.IMAGE_ENCODING_JPEG,
)
# A PNG/JPEG header is read before any pixel is decoded; anything larger than the camera is refused.
_PIL_FORMATS: dict[int, str] = {types_pb2.IMAGE_ENCODING_PNG: "PNG", types_pb2.IMAGE_ENCODING_JPEG: "JPEG"}


class ConversionError(ValueError):
    """A message does not match the policy spec or is malformed."""


def encode_config_override(key: str, value: str | float | int | bool) -> sg_pb2.ConfigOverride:
    """One ``OpenSessionRequest.config_overrides`` entry, its oneof chosen by the value's type
    (bool before int: a bool is an int in Python). The safeguard validates key and value."""
    o = sg_pb2.ConfigOverride(key=key)
    if isinstance(value, bool):
        o.bool_value = value
    elif isinstance(value, int):
        o.int_value = value
    elif isinstance(value, float):
        o.number_value = value
    elif isinstance(value, str):
        o.string_value = value
    else:
        raise ConversionError(f"config override {key!r}: a value must be a bool, int, float or string")
    return o


def policy_info_to_proto(spec: PolicySpec, out: inf_pb2.PolicyInfo | None = None) -> inf_pb2.PolicyInfo:
    msg = inf_pb2.PolicyInfo() if out is None else out
    msg.policy_id = spec.policy_id
    msg.digest = spec.digest
    msg.kind = _KIND_TO_PROTO[spec.kind]
    msg.action_dim = spec.action_size
    msg.action_names.extend(spec.action_names)
    msg.chunk_size = spec.chunk_size
    msg.feature_dim = spec.feature_dim
    msg.control_hz = spec.control_hz
    obs = msg.observation_spec
    obs.state_size = spec.state_size
    obs.state_names.extend(spec.state_names)
    obs.environment_state_size = spec.environment_state_size
    for cam in spec.cameras:
        c = obs.cameras.add(name=cam.name, height=cam.height, width=cam.width)
        c.accepted_encodings.extend(ACCEPTED_ENCODINGS)
    obs.position_indices.extend(spec.position_indices)
    msg.action_scales.extend(float(x) for x in spec.action_scale)
    return msg


def policy_spec_from_proto(msg: inf_pb2.PolicyInfo) -> PolicySpec:
    """Inverse of `policy_info_to_proto`; raises ConversionError on an inconsistent message."""
    if msg.kind not in _KIND_FROM_PROTO:
        raise ConversionError(f"unknown policy kind {msg.kind}")
    obs = msg.observation_spec
    try:
        return PolicySpec(
            policy_id=msg.policy_id,
            kind=_KIND_FROM_PROTO[msg.kind],
            state_names=tuple(obs.state_names),
            action_names=tuple(msg.action_names),
            environment_state_size=obs.environment_state_size,
            cameras=tuple(CameraSpec(c.name, c.height, c.width) for c in obs.cameras),
            chunk_size=msg.chunk_size,
            feature_dim=msg.feature_dim,
            control_hz=msg.control_hz,
            digest=msg.digest,
            position_indices=tuple(obs.position_indices),
            action_scale=np.asarray(msg.action_scales, dtype=np.float32),
        )
    except (ValueError, TypeError) as exc:
        raise ConversionError(f"inconsistent PolicyInfo: {exc}") from exc


def encode_observation(
    obs: Observation,
    *,
    encoding: int = types_pb2.IMAGE_ENCODING_RAW_RGB8,
    out: types_pb2.Observation | None = None,
) -> types_pb2.Observation:
    """Encode an observation; images as raw RGB8 (default), PNG or JPEG (needs pillow)."""
    msg = types_pb2.Observation() if out is None else out
    msg.timestamp_ns = obs.timestamp_ns
    msg.step_index = obs.step_index
    encode_tensor(np.asarray(obs.state, dtype=np.float32), msg.state)
    if obs.environment_state is not None:
        encode_tensor(np.asarray(obs.environment_state, dtype=np.float32), msg.environment_state)
    for name, image in obs.images.items():
        h, w, _ = image.shape
        if encoding == types_pb2.IMAGE_ENCODING_RAW_RGB8:
            data = np.ascontiguousarray(image, dtype=np.uint8).tobytes()
        else:
            from PIL import Image as PILImage

            buf = io.BytesIO()
            PILImage.fromarray(np.ascontiguousarray(image, dtype=np.uint8), "RGB").save(
                buf, format=_PIL_FORMATS[encoding]
            )
            data = buf.getvalue()
        msg.images.add(camera=name, encoding=encoding, height=h, width=w, data=data)
    return msg


def decode_state(msg: types_pb2.Observation, spec: PolicySpec) -> npt.NDArray[np.float32]:
    """(S,) float32 observation.state, validated (shape, dtype, finite)."""
    if not msg.HasField("state"):
        raise ConversionError("observation.state is missing")
    try:
        state = decode_tensor(msg.state, name="observation.state", dtype=np.float32, shape=(spec.state_size,))
    except TensorError as exc:
        raise ConversionError(str(exc)) from None
    return state  # type: ignore[return-value]


def _decode_image(img: types_pb2.Image, cam: CameraSpec) -> npt.NDArray[np.uint8]:
    if img.height != cam.height or img.width != cam.width:
        raise ConversionError(
            f"camera {cam.name!r}: expected {cam.height}x{cam.width}, got {img.height}x{img.width}"
        )
    if img.encoding == types_pb2.IMAGE_ENCODING_RAW_RGB8:
        want = cam.height * cam.width * 3
        if len(img.data) != want:
            raise ConversionError(f"camera {cam.name!r}: raw RGB8 needs {want} bytes, got {len(img.data)}")
        return np.frombuffer(img.data, dtype=np.uint8).reshape(cam.height, cam.width, 3)
    fmt = _PIL_FORMATS.get(img.encoding)
    if fmt is None:
        raise ConversionError(f"camera {cam.name!r}: unknown or unspecified image encoding {img.encoding}")
    from PIL import Image as PILImage
    from PIL import UnidentifiedImageError

    try:
        with PILImage.open(io.BytesIO(img.data), formats=[fmt]) as pil:
            # The header is checked before decoding pixels: no decompression bombs.
            if pil.size != (cam.width, cam.height):
                raise ConversionError(
                    f"camera {cam.name!r}: {fmt} is {pil.size[0]}x{pil.size[1]}, expected {cam.width}x{cam.height}"
                )
            rgb = np.asarray(pil.convert("RGB"), dtype=np.uint8)
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ConversionError(f"camera {cam.name!r}: not a valid {fmt} image ({exc})") from None
    return rgb


def decode_observation(msg: types_pb2.Observation, spec: PolicySpec) -> Observation:
    """Validate an Observation against ``spec`` (names, shapes, dtypes, encodings) and decode it."""
    state = decode_state(msg, spec)
    env = None
    if spec.environment_state_size:
        if not msg.HasField("environment_state"):
            raise ConversionError("observation.environment_state is missing")
        try:
            env = decode_tensor(
                msg.environment_state,
                name="observation.environment_state",
                dtype=np.float32,
                shape=(spec.environment_state_size,),
            )
        except TensorError as exc:
            raise ConversionError(str(exc)) from None
    elif msg.HasField("environment_state"):
        raise ConversionError("observation.environment_state given but the policy reads none")
    cams = {c.name: c for c in spec.cameras}
    images: dict[str, npt.NDArray[np.uint8]] = {}
    for img in msg.images:
        cam = cams.get(img.camera)
        if cam is None:
            raise ConversionError(f"unknown camera {img.camera!r}; the policy reads {sorted(cams)}")
        if img.camera in images:
            raise ConversionError(f"camera {img.camera!r} given twice")
        images[img.camera] = _decode_image(img, cam)
    missing = sorted(set(cams) - set(images))
    if missing:
        raise ConversionError(f"missing images for cameras {missing}")
    if msg.step_index < 0:
        raise ConversionError(f"observation.step_index must be >= 0, got {msg.step_index}")
    frozen: Mapping[str, npt.NDArray[np.uint8]] = MappingProxyType(images)
    return Observation(
        state=state,
        environment_state=env,  # type: ignore[arg-type]
        images=frozen,
        timestamp_ns=msg.timestamp_ns,
        step_index=msg.step_index,
    )
