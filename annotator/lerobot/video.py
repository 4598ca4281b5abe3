"""Camera streams as LeRobot videos (PyAV): encode shard JPEGs to mp4, decode mp4 frames back.

LeRobot 0.6.1 records AV1 (libsvtav1), yuv420p, GOP 2 and decodes with PyAV (libdav1d) or torchcodec;
we encode the same way (``--video-codec h264`` for players and old decoders). One frame per row, pts =
the row's position in the file at a time base of ``1/fps``: LeRobot looks a frame up at
``from_timestamp + timestamp`` and needs the nearest pts within 1e-4 s.

Determinism: SVT-AV1 gives byte-identical streams for the same frames and options whatever its thread
count (measured: lp=1, 4 and the default); x264's output depends on its thread count, so it is fixed
(``H264_THREADS``) instead of following the machine's cores. The mp4 muxer writes no creation time
(``fflags=+bitexact``).

Quality: the default CRFs were chosen so that every decoded frame is >= 35 dB PSNR against the shard's
JPEG (tests/test_lerobot_export.py); the ceiling set by yuv420p and the RGB<->YUV conversion is ~40 dB.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from annotator.errors import ExportError, LogError, MissingExtraError

VideoCodec = Literal["av1", "h264"]

# codec -> (PyAV encoder, default options). GOP 2 as LeRobot's writer (cheap random access).
ENCODERS: dict[str, tuple[str, dict[str, str]]] = {
    "av1": ("libsvtav1", {"g": "2", "crf": "18", "preset": "8"}),
    "h264": ("libx264", {"g": "2", "crf": "14", "preset": "medium"}),
}
PIX_FMT = "yuv420p"
H264_THREADS = 4


def _av() -> Any:
    # SVT-AV1 prints its configuration (and a thread-priority warning) to stderr at every stream start
    # unless told to keep to errors.
    os.environ.setdefault("SVT_LOG", "1")
    try:
        import av
    except ImportError as err:  # pragma: no cover - av is a core dependency
        raise MissingExtraError("av", "lerobot", "Video encoding") from err
    return av


@dataclass(frozen=True)
class VideoSpec:
    codec: VideoCodec
    fps: int
    width: int
    height: int

    def info(self) -> dict[str, Any]:
        """The ``info`` block of a LeRobot video feature (as lerobot's writer fills it)."""
        _, opts = ENCODERS[self.codec]
        return {
            "video.height": self.height,
            "video.width": self.width,
            "video.codec": self.codec,
            "video.pix_fmt": PIX_FMT,
            "video.fps": self.fps,
            "video.channels": 3,
            "has_audio": False,
            "video.g": int(opts["g"]),
            "video.crf": int(opts["crf"]),
            "video.preset": opts["preset"] if not opts["preset"].isdigit() else int(opts["preset"]),
            "is_depth_map": False,
        }


def decode_image(data: bytes, where: str) -> np.ndarray:
    """A JPEG/PNG payload -> (H, W, 3) uint8 RGB."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ExportError(f"{where}: the image does not decode (corrupt JPEG/PNG); re-run 'annotate shard'")
    return np.ascontiguousarray(img[:, :, ::-1])


class VideoWriter:
    """Frames appended in order to one mp4 (a v3.0 file holds several episodes back to back)."""

    def __init__(self, path: Path, spec: VideoSpec) -> None:
        av = _av()
        if spec.width % 2 or spec.height % 2:
            raise ExportError(
                f"{path}: {spec.width}x{spec.height} images cannot be stored as yuv420p video (odd size); "
                "crop the camera to an even width and height"
            )
        name, opts = ENCODERS[spec.codec]
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.spec = spec
        self._c = av.open(str(self.path), "w", format="mp4", options={"fflags": "+bitexact"})
        self._s = self._c.add_stream(name, rate=spec.fps, options=dict(opts))
        self._s.width, self._s.height, self._s.pix_fmt = spec.width, spec.height, PIX_FMT
        if spec.codec == "h264":  # x264's output depends on its thread count: fix it, not the machine's cores
            self._s.codec_context.thread_count = H264_THREADS
        self.frames = 0

    def add(self, rgb: np.ndarray) -> None:
        av = _av()
        if rgb.shape != (self.spec.height, self.spec.width, 3):
            raise ExportError(
                f"{self.path}: frame {self.frames} is {rgb.shape[1]}x{rgb.shape[0]}, the camera's others are "
                f"{self.spec.width}x{self.spec.height}; a camera must keep one size"
            )
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        frame.pts = self.frames
        for packet in self._s.encode(frame):
            self._c.mux(packet)
        self.frames += 1

    def close(self) -> None:
        for packet in self._s.encode():
            self._c.mux(packet)
        self._c.close()


def decode_video(path: Path) -> Iterator[tuple[float, np.ndarray]]:
    """(time in s, (H, W, 3) uint8 RGB) of every frame of an mp4, in order."""
    av = _av()
    try:
        container = av.open(str(path))
    except (OSError, av.error.FFmpegError) as err:
        raise ExportError(f"{path}: not a readable video ({err}); the dataset is damaged") from err
    with container:
        stream = container.streams.video[0]
        for frame in container.decode(stream):
            yield float(frame.time or 0.0), frame.to_ndarray(format="rgb24")


def video_frames(path: Path, start_s: float, end_s: float, fps: int) -> Iterator[tuple[int, np.ndarray]]:
    """(frame number from ``start_s``, RGB) of the frames with ``start_s <= t < end_s`` (half a frame of
    slack), seeking to the keyframe before ``start_s``."""
    av = _av()
    half = 0.5 / fps
    try:
        container = av.open(str(path))
    except (OSError, av.error.FFmpegError) as err:
        raise LogError(f"{path}: not a readable video ({err}); the LeRobot dataset is damaged") from err
    with container:
        stream = container.streams.video[0]
        if start_s > 0 and stream.time_base is not None:
            container.seek(int(max(0.0, start_s - half) / stream.time_base), stream=stream, backward=True)
        for frame in container.decode(stream):
            t = float(frame.time or 0.0)
            if t < start_s - half:
                continue
            if t >= end_s - half:
                break
            yield int(round((t - start_s) * fps)), frame.to_ndarray(format="rgb24")


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two uint8 images (inf when equal)."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * float(np.log10(255.0**2 / mse))


def encode_all(path: Path, spec: VideoSpec, frames: Iterable[np.ndarray]) -> int:
    """Write ``frames`` to ``path``; the number written."""
    w = VideoWriter(path, spec)
    try:
        for f in frames:
            w.add(f)
    finally:
        w.close()
    return w.frames
