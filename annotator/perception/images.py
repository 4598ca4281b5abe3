"""Decoding of the ingest stage's encoded images (rows of ``ingest_image`` tables).

Depth becomes float32 metres (``16UC1``/``mono16`` times the camera's ``depth_scale``; ``32FC1`` is
metres already; PNG payloads are 16-bit). Segmentation (``mono16``/``16UC1``/PNG) becomes integer ids.
Colour (JPEG/PNG, ``rgb8``/``bgr8``/``mono8``) becomes an (H, W, 3) uint8 RGB array.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from annotator.errors import GeometryError

# Raw (uncompressed) depth encodings: the decoded shape is the row's (height, width).
RAW_DEPTH_ENCODINGS = ("16uc1", "mono16", "32fc1")


def _raw(data: bytes, width: int, height: int, step: int, dtype: str, channels: int, where: str,
         copy: bool = True) -> np.ndarray:
    """The pixels of a raw payload as (H, W[, C]) ``dtype``; ``copy=False``: a read-only view when the
    rows are packed (the caller converts it anyway)."""
    item = np.dtype(dtype).itemsize * channels
    step = step or width * item
    if len(data) < step * height or step < width * item:
        raise GeometryError(f"{where}: image payload of {len(data)} bytes is too short for {width}x{height} "
                            f"(step {step}); re-ingest the log")
    rows = np.frombuffer(data, dtype=np.uint8, count=step * height).reshape(height, step)
    if not copy and step == width * item:
        arr = rows.view(dtype)
    else:
        arr = rows[:, : width * item].copy().view(dtype)
    return arr.reshape(height, width, channels) if channels > 1 else arr.reshape(height, width)


def _imdecode(data: bytes, flags: int, where: str) -> np.ndarray:
    import cv2

    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if img is None:
        raise GeometryError(f"{where}: the compressed image cannot be decoded; check the topic's format")
    return img


def decode_depth_units(row: dict[str, Any], depth_scale: float, where: str = "depth") -> tuple[np.ndarray, float]:
    """A depth image row as stored -> ((H, W) array, its units per metre).

    ``16UC1``/``mono16`` and 16-bit PNG: uint16 in units of ``depth_scale`` metres (units per metre
    ``1 / depth_scale``); ``32FC1``: float32 metres (1.0). A PNG that is not 16-bit is an error (depth is
    never 8-bit). The array may be a read-only view of ``row["data"]``. Rerun's ``DepthImage(meter=)``
    takes the second value as is; ``decode_depth`` converts to metres.
    """
    import cv2

    enc = str(row["encoding"]).lower()
    data, w, h, step = row["data"], int(row["width"]), int(row["height"]), int(row["step"] or 0)
    if not depth_scale > 0:
        raise GeometryError(f"{where}: depth_scale {depth_scale} is not positive; fix [cameras.*] depth_scale")
    if enc in ("16uc1", "mono16"):
        return _raw(data, w, h, step, "<u2", 1, where, copy=False), 1.0 / depth_scale
    if enc == "32fc1":
        return _raw(data, w, h, step, "<f4", 1, where, copy=False), 1.0
    if enc in ("png", "16uc1; png compressed", "compresseddepth") or bytes(data[:8]) == b"\x89PNG\r\n\x1a\n":
        img = _imdecode(data, cv2.IMREAD_UNCHANGED, where)
        if img.dtype != np.uint16:
            raise GeometryError(f"{where}: depth PNG is {img.dtype}, expected 16-bit; never store depth in 8 bits")
        return img, 1.0 / depth_scale
    raise GeometryError(f"{where}: depth encoding '{row['encoding']}' is not supported (16UC1, 32FC1, PNG)")


def decode_depth(row: dict[str, Any], depth_scale: float, where: str = "depth") -> np.ndarray:
    """A depth image row -> (H, W) float32 metres (0 or NaN where the sensor saw nothing)."""
    arr, _ = decode_depth_units(row, depth_scale, where)
    if arr.dtype == np.uint16:
        return np.multiply(arr, np.float32(depth_scale), dtype=np.float32)
    return arr.astype(np.float32)


def decode_ids(row: dict[str, Any], where: str = "segmentation") -> np.ndarray:
    """An instance-segmentation row -> (H, W) integer ids (0 = background): uint16 for the 16-bit raw
    encodings (a read-only view of the payload when its rows are packed: ids are only compared), else int32."""
    import cv2

    enc = str(row["encoding"]).lower()
    data, w, h, step = row["data"], int(row["width"]), int(row["height"]), int(row["step"])
    if enc in ("16uc1", "mono16"):
        return _raw(data, w, h, step, "<u2", 1, where, copy=False).astype(np.uint16, copy=False)
    if enc in ("32sc1",):
        return _raw(data, w, h, step, "<i4", 1, where, copy=False).astype(np.int32)
    if enc == "mono8" or enc == "8uc1":
        return _raw(data, w, h, step, "u1", 1, where, copy=False).astype(np.int32)
    if enc == "png":
        return _imdecode(data, cv2.IMREAD_UNCHANGED, where).astype(np.int32)
    raise GeometryError(f"{where}: segmentation encoding '{row['encoding']}' is not supported (mono16, PNG)")


def decode_rgb(row: dict[str, Any], where: str = "rgb") -> np.ndarray:
    """A colour image row -> (H, W, 3) uint8 RGB."""
    import cv2

    enc = str(row["encoding"]).lower()
    data, w, h, step = row["data"], int(row["width"]), int(row["height"]), int(row["step"])
    if enc == "rgb8":
        return _raw(data, w, h, step, "u1", 3, where)
    if enc == "bgr8":
        return _raw(data, w, h, step, "u1", 3, where)[..., ::-1].copy()
    if enc == "mono8":
        g = _raw(data, w, h, step, "u1", 1, where)
        return np.repeat(g[..., None], 3, axis=2)
    if enc in ("jpeg", "jpg", "png"):
        return _imdecode(data, cv2.IMREAD_COLOR, where)[..., ::-1].copy()
    raise GeometryError(f"{where}: colour encoding '{row['encoding']}' is not supported")
