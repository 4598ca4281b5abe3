"""The ROS typestores and the message constructors shared by the simulator's writers and the sources.

Messages are rosbags dataclasses of the ROS 2 Humble typestore (``TYPESTORE``); type names are written
``"sensor_msgs/msg/Image"``. ``to_ros1`` converts such a message to the ROS 1 (Noetic) type of the same
name (``Header`` gains ``seq``; ``CameraInfo.d/k/r/p`` become ``D/K/R/P``) for ROS 1 bags.

Transforms follow the project convention: ``T_parent_child`` (4x4) maps points of the child frame into
the parent frame, ``p_parent = T_parent_child @ p_child``; that is what a TF message between
``header.frame_id = parent`` and ``child_frame_id = child`` carries.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

from annotator.geometry import quat_xyzw_from_matrix

TYPESTORE: Typestore = get_typestore(Stores.ROS2_HUMBLE)

# Message types of ROS 2 that ROS 1 Noetic's store lacks, with their ROS 1 definition.
_ROS1_EXTRA = {
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "tf/msg/tfMessage": "geometry_msgs/TransformStamped[] transforms\n",
}

_T = TYPESTORE.types
Time = _T["builtin_interfaces/msg/Time"]
Header = _T["std_msgs/msg/Header"]
CompressedImage = _T["sensor_msgs/msg/CompressedImage"]
Image = _T["sensor_msgs/msg/Image"]
CameraInfo = _T["sensor_msgs/msg/CameraInfo"]
RegionOfInterest = _T["sensor_msgs/msg/RegionOfInterest"]
JointState = _T["sensor_msgs/msg/JointState"]
TFMessage = _T["tf2_msgs/msg/TFMessage"]
TransformStamped = _T["geometry_msgs/msg/TransformStamped"]
Transform = _T["geometry_msgs/msg/Transform"]
Vector3 = _T["geometry_msgs/msg/Vector3"]
Quaternion = _T["geometry_msgs/msg/Quaternion"]
Point = _T["geometry_msgs/msg/Point"]
Pose = _T["geometry_msgs/msg/Pose"]
PoseArray = _T["geometry_msgs/msg/PoseArray"]
String = _T["std_msgs/msg/String"]


@functools.cache
def ros1_typestore() -> Typestore:
    """ROS 1 Noetic's typestore plus the few ROS 2 types our logs use that Noetic lacks."""
    store = get_typestore(Stores.ROS1_NOETIC)
    for name, text in _ROS1_EXTRA.items():
        if name not in store.types:
            store.register(get_types_from_msg(text, name))
    return store


def normalize_msgtype(name: str) -> str:
    """``pkg/msg/Type`` of a type name; ``pkg/Type`` (the ROS 1 spelling, which some rosbag2 and MCAP
    writers keep) gains its ``/msg/``."""
    parts = name.strip().split("/")
    if len(parts) == 2 and all(parts):
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()


# Old ROS 1 definitions (before Fuerte) embed the header as roslib/Header; the parser reads the
# field ``Header header`` as std_msgs/Header, which such a bag never defines.
_LEGACY_ALIASES = {"std_msgs/msg/Header": "roslib/msg/Header"}


def complete_types(typs: dict[str, Any], default: Typestore) -> dict[str, Any]:
    """``typs`` (rosbags field definitions) plus every type they reference but do not define.

    A missing ``std_msgs/Header`` is the embedded ``roslib/Header`` where there is one; any other
    missing type comes from ``default`` (the distribution's store). References neither defines stay
    missing (decoding them fails with the type's name).
    """
    out = dict(typs)
    todo = list(out)
    while todo:
        fields = out[todo.pop()][1]
        for _name, desc in fields:
            for ref in _references(desc):
                if ref in out:
                    continue
                alias = _LEGACY_ALIASES.get(ref)
                if alias in out:
                    out[ref] = out[alias]
                elif ref in default.fielddefs:
                    out[ref] = default.fielddefs[ref]
                else:
                    continue
                todo.append(ref)
    return out


def _references(desc: Any) -> list[str]:
    """Type names a rosbags field descriptor refers to (``(NAME, t)``, ``(ARRAY|SEQUENCE, (desc, n))``)."""
    kind, arg = desc
    if kind == Nodetype.NAME:
        return [arg]
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        return _references(arg[0])
    return []


@functools.cache
def msgdef(msgtype: str) -> str:
    """The concatenated ``ros2msg`` definition of ``msgtype`` (the MCAP schema data)."""
    return TYPESTORE.generate_msgdef(msgtype, ros_version=2)[0]


def serialize(msg: object, msgtype: str | None = None) -> bytes:
    """CDR bytes of a ROS 2 message object (little endian)."""
    return bytes(TYPESTORE.serialize_cdr(msg, msgtype or msg.__msgtype__))  # type: ignore[attr-defined]


def deserialize(data: bytes | memoryview, msgtype: str) -> Any:
    """The ROS 2 message object of CDR bytes (raises rosbags' errors on malformed data)."""
    return TYPESTORE.deserialize_cdr(data, msgtype)


# --------------------------------------------------------------------------------- constructors


def stamp(stamp_ns: int) -> Any:
    """builtin_interfaces/msg/Time of an int64 nanosecond stamp (non-negative)."""
    ns = int(stamp_ns)
    if ns < 0:
        raise ValueError(f"stamp {ns} ns is negative; ROS time stamps are unsigned")
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_ns(t: Any) -> int:
    """Nanoseconds of a builtin_interfaces/msg/Time (ROS 1 or ROS 2)."""
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def header(stamp_ns: int, frame_id: str) -> Any:
    return Header(stamp=stamp(stamp_ns), frame_id=frame_id)


def compressed_image(stamp_ns: int, frame_id: str, fmt: str, data: bytes | NDArray[np.uint8]) -> Any:
    """sensor_msgs/msg/CompressedImage; ``fmt`` e.g. ``"jpeg"`` or ``"png"``."""
    buf = np.frombuffer(bytes(data), dtype=np.uint8) if not isinstance(data, np.ndarray) else data
    return CompressedImage(
        header=header(stamp_ns, frame_id), format=fmt, data=buf.astype(np.uint8, copy=False)
    )


_ENCODING_DTYPE = {
    "16UC1": (np.uint16, 1),
    "mono16": (np.uint16, 1),
    "32FC1": (np.float32, 1),
    "mono8": (np.uint8, 1),
    "8UC1": (np.uint8, 1),
    "rgb8": (np.uint8, 3),
    "bgr8": (np.uint8, 3),
    "rgba8": (np.uint8, 4),
    "bgra8": (np.uint8, 4),
    "32SC1": (np.int32, 1),
}


def image(stamp_ns: int, frame_id: str, encoding: str, array: NDArray[Any]) -> Any:
    """sensor_msgs/msg/Image of an (H, W) or (H, W, C) array, little endian, rows contiguous."""
    arr = np.asarray(array)
    if encoding in _ENCODING_DTYPE:
        dtype, channels = _ENCODING_DTYPE[encoding]
        if arr.dtype != dtype:
            raise ValueError(f"encoding {encoding} needs dtype {np.dtype(dtype).name}, got {arr.dtype}")
        got = 1 if arr.ndim == 2 else arr.shape[2]
        if got != channels:
            raise ValueError(f"encoding {encoding} needs {channels} channel(s), got {got}")
    if arr.ndim not in (2, 3):
        raise ValueError(f"image array must be (H, W) or (H, W, C), got shape {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))
    height, width = arr.shape[:2]
    step = arr.strides[0]
    return Image(
        header=header(stamp_ns, frame_id),
        height=int(height),
        width=int(width),
        encoding=encoding,
        is_bigendian=0,
        step=int(step),
        data=arr.view(np.uint8).reshape(-1),
    )


def camera_info(
    stamp_ns: int,
    frame_id: str,
    width: int,
    height: int,
    K: ArrayLike,
    D: ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0),
    distortion_model: str = "plumb_bob",
) -> Any:
    """sensor_msgs/msg/CameraInfo with K (3x3 or 9), D, R = I and P = [K | 0]."""
    k = np.asarray(K, dtype=np.float64).reshape(9)
    p = np.zeros((3, 4), dtype=np.float64)
    p[:, :3] = k.reshape(3, 3)
    return CameraInfo(
        header=header(stamp_ns, frame_id),
        height=int(height),
        width=int(width),
        distortion_model=distortion_model,
        d=np.asarray(D, dtype=np.float64).reshape(-1),
        k=k,
        r=np.eye(3, dtype=np.float64).reshape(9),
        p=p.reshape(12),
        binning_x=0,
        binning_y=0,
        roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )


def _f64(values: ArrayLike | None) -> NDArray[np.float64]:
    if values is None:
        return np.zeros(0, dtype=np.float64)
    return np.asarray(values, dtype=np.float64).reshape(-1)


def joint_state(
    stamp_ns: int,
    names: Sequence[str],
    position: ArrayLike,
    velocity: ArrayLike | None = None,
    effort: ArrayLike | None = None,
    frame_id: str = "",
) -> Any:
    """sensor_msgs/msg/JointState; velocity/effort empty when not given."""
    pos = _f64(position)
    if len(pos) != len(names):
        raise ValueError(f"{len(names)} joint names but {len(pos)} positions")
    vel, eff = _f64(velocity), _f64(effort)
    for what, arr in (("velocities", vel), ("efforts", eff)):
        if len(arr) not in (0, len(names)):
            raise ValueError(f"{len(names)} joint names but {len(arr)} {what}")
    return JointState(
        header=header(stamp_ns, frame_id), name=list(names), position=pos, velocity=vel, effort=eff
    )


def transform_stamped(parent: str, child: str, T_parent_child: ArrayLike, stamp_ns: int) -> Any:
    T = np.asarray(T_parent_child, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_{parent}_{child} must be 4x4, got {T.shape}")
    t = T[:3, 3]
    q = quat_xyzw_from_matrix(T[:3, :3])
    return TransformStamped(
        header=header(stamp_ns, parent),
        child_frame_id=child,
        transform=Transform(
            translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
            rotation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        ),
    )


def tf_message(transforms: Sequence[tuple[str, str, ArrayLike, int]]) -> Any:
    """tf2_msgs/msg/TFMessage of ``(parent, child, T_parent_child, stamp_ns)`` tuples."""
    return TFMessage(transforms=[transform_stamped(p, c, T, s) for p, c, T, s in transforms])


def string(text: str) -> Any:
    return String(data=text)


def pose_array(stamp_ns: int, frame_id: str, positions: ArrayLike, quaternions_xyzw: ArrayLike) -> Any:
    """geometry_msgs/msg/PoseArray of (N, 3) positions and (N, 4) quaternions (x, y, z, w)."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    quat = np.asarray(quaternions_xyzw, dtype=np.float64).reshape(-1, 4)
    if len(pos) != len(quat):
        raise ValueError(f"{len(pos)} positions but {len(quat)} quaternions")
    poses = [
        Pose(
            position=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        )
        for p, q in zip(pos, quat, strict=True)
    ]
    return PoseArray(header=header(stamp_ns, frame_id), poses=poses)


# ---------------------------------------------------------------------------------- ROS 1 <-> 2


def _field(obj: Any, name: str) -> Any:
    """Field ``name`` of a message, accepting the ROS 1 upper-case spelling (``K`` for ``k``)."""
    try:
        return getattr(obj, name)
    except AttributeError:
        for alt in (name.lower(), name.upper()):
            if hasattr(obj, alt):
                return getattr(obj, alt)
        raise


def to_ros1(msg: Any, msgtype: str | None = None) -> Any:
    """The ROS 1 Noetic message of the same type (field by field, case-insensitively; seq = 0)."""
    store = ros1_typestore()
    name = msgtype or msg.__msgtype__
    try:
        cls = store.types[name]
    except KeyError as err:
        raise ValueError(f"message type {name} has no ROS 1 definition") from err
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cast(Any, cls)):
        if f.name == "seq" and name == "std_msgs/msg/Header":
            kwargs["seq"] = 0
            continue
        value = _field(msg, f.name)
        kwargs[f.name] = _convert_value(value)
    return cls(**kwargs)


def _convert_value(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        msgtype = getattr(value, "__msgtype__", "")
        if msgtype in ("builtin_interfaces/msg/Time", "builtin_interfaces/msg/Duration"):
            return ros1_typestore().types[msgtype](sec=value.sec, nanosec=value.nanosec)  # type: ignore[attr-defined]
        return to_ros1(value, msgtype)
    if isinstance(value, list):
        return [_convert_value(v) for v in value]
    return value
