"""Object detectors behind one interface: an image in, labelled boxes with scores (and masks) out.

``make_detector(cfg, metadata, episode)`` picks the back-end named by ``[graph] detector``:

- ``sim``: boxes and masks from the simulator's instance segmentation (ids -> labels through the
  episode metadata ``segmentation_labels``; only labels in ``[graph] classes``), with the optional,
  seeded noise model of ``[graph.noise]`` (box jitter, misses, false positives, masks dropped) to
  emulate a real detector.
- ``precomputed``: detections made elsewhere, read from a JSON Lines file (docs/detections.md).
- ``yolo-world``: ultralytics' YOLO-World with a local weights file and ``set_classes(classes)``
  (the ``yolo`` extra); nothing is downloaded.

Boxes are ``(x1, y1, x2, y2)`` in pixel-edge coordinates of the image (see ``backprojection``).
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from annotator.errors import DetectorError, MissingExtraError


@dataclass(frozen=True)
class Detection:
    label: str
    score: float
    bbox: tuple[float, float, float, float]  # x1, y1, x2, y2, pixel edges
    mask: np.ndarray | None = field(default=None, compare=False, repr=False)  # (H, W) bool, or None
    # The mask as flat (row-major) pixel indices in ascending order: what the sim detector gives (no
    # full-image array per object). A detection has a mask, pixels or neither (box only).
    pixels: np.ndarray | None = field(default=None, compare=False, repr=False)

    def pixel_index(self) -> np.ndarray | None:
        """The mask's flat pixel indices (ascending), or None for a box-only detection."""
        if self.pixels is not None:
            return self.pixels
        return np.flatnonzero(self.mask) if self.mask is not None else None

    def mask_image(self, width: int, height: int) -> np.ndarray | None:
        """The mask as an (H, W) bool array, or None for a box-only detection."""
        if self.mask is not None or self.pixels is None:
            return self.mask
        m = np.zeros(height * width, dtype=bool)
        m[self.pixels] = True
        return m.reshape(height, width)


@dataclass(frozen=True)
class DetectorInput:
    """One image to detect in. Pixels are decoded only when a back-end asks for them."""

    episode: str
    camera: str
    frame_index: int
    stamp_ns: int  # the image's header stamp
    width: int
    height: int
    rgb: Callable[[], np.ndarray] | None = None  # (H, W, 3) uint8 RGB
    segmentation: Callable[[], np.ndarray] | None = None  # (H, W) int ids (simulator only)


class Detector(Protocol):
    name: str

    def detect(self, image: DetectorInput) -> list[Detection]: ...


def box_of_mask(mask: np.ndarray) -> tuple[float, float, float, float]:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1)


def id_pixels(seg: np.ndarray, ids: Any) -> dict[int, np.ndarray]:
    """``{id: flat pixel indices (ascending)}`` of the ``ids`` present in a segmentation image: one pass
    over the image for the ids' range, then a split of the (few) object pixels."""
    wanted = sorted({int(i) for i in ids})
    if not wanted:
        return {}
    flat = seg.ravel()
    lo, hi = wanted[0], wanted[-1]
    cand = np.flatnonzero(flat == lo) if lo == hi else np.flatnonzero((flat >= lo) & (flat <= hi))
    if cand.size == 0:
        return {}
    if lo == hi:
        return {lo: cand}
    vals = flat[cand]
    out = {}
    for i in wanted:
        pix = cand[vals == i]
        if pix.size:
            out[i] = pix
    return out


def clip_box(b: Sequence[float], w: int, h: int) -> tuple[float, float, float, float]:
    """A box ``[x1, y1, x2, y2]`` (pixel edges) clipped to the image ``[0, W] x [0, H]``."""
    x1, y1, x2, y2 = (float(v) for v in b)
    x1, x2 = min(max(x1, 0.0), float(w)), min(max(x2, 0.0), float(w))
    y1, y2 = min(max(y1, 0.0), float(h)), min(max(y2, 0.0), float(h))
    return x1, y1, x2, y2


# --------------------------------------------------------------------------------- sim


class SimDetector:
    """Boxes and masks of the simulator's instance segmentation, with an optional seeded noise model."""

    name = "sim"

    def __init__(self, labels: dict[int, str], classes: Sequence[str], noise: Any = None, episode: str = "",
                 where: str = "metadata") -> None:
        self.classes = tuple(classes)
        wanted = set(self.classes)
        self.ids = {i: lab for i, lab in sorted(labels.items()) if lab in wanted}
        # Order of output: the order of [graph] classes, then id.
        self.order = sorted(self.ids, key=lambda i: (self.classes.index(self.ids[i]), i))
        self.noise = noise
        self.episode = episode
        if not self.classes:
            raise DetectorError(f"{where}: [graph] classes is empty; list the object labels to keep")

    def _rng(self, frame_index: int) -> np.random.Generator:
        seed = int(getattr(self.noise, "seed", 0))
        return np.random.default_rng([seed & 0xFFFFFFFF, zlib.crc32(self.episode.encode()), frame_index])

    def _noisy(self) -> bool:
        n = self.noise
        return n is not None and (n.box_jitter_px > 0 or n.miss_rate > 0 or n.false_positive_rate > 0
                                  or not getattr(n, "masks", True))

    def _groups(self, seg: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """(id, flat pixel indices ascending) of every wanted id present, in output order."""
        found = id_pixels(seg, self.ids)
        return [(i, found[i]) for i in self.order if i in found]

    def detect(self, image: DetectorInput) -> list[Detection]:
        if image.segmentation is None:
            return []
        seg = image.segmentation()
        h, w = seg.shape
        out: list[Detection] = []
        rng = self._rng(image.frame_index) if self._noisy() else None
        n = self.noise
        for i, pix in self._groups(seg):
            rows = pix // w
            cols = pix - rows * w
            box = float(cols.min()), float(rows[0]), float(cols.max() + 1), float(rows[-1] + 1)
            score = 1.0
            pixels: np.ndarray | None = pix
            if rng is not None and n is not None:
                if rng.random() < n.miss_rate:
                    continue
                if n.box_jitter_px > 0:
                    box = clip_box((np.asarray(box) + rng.normal(0.0, n.box_jitter_px, 4)).tolist(), w, h)
                    if box[2] - box[0] < 1 or box[3] - box[1] < 1:
                        continue
                score = float(rng.uniform(0.5, 1.0))
                if getattr(n, "masks", True):  # the mask clipped to the (jittered) box
                    inside = ((rows >= math.floor(box[1])) & (rows < math.ceil(box[3]))
                              & (cols >= math.floor(box[0])) & (cols < math.ceil(box[2])))
                    pixels = pix[inside]
                else:
                    pixels = None
            out.append(Detection(self.ids[i], score, box, None, pixels))
        if rng is not None and n is not None and n.false_positive_rate > 0:
            lo, hi = _score_range(n)
            for _ in range(int(rng.poisson(n.false_positive_rate))):
                bw, bh = rng.uniform(0.04, 0.15) * w, rng.uniform(0.04, 0.15) * h
                x1, y1 = rng.uniform(0, w - bw), rng.uniform(0, h - bh)
                label = self.classes[int(rng.integers(len(self.classes)))]
                out.append(Detection(label, float(rng.uniform(lo, hi)), (x1, y1, x1 + bw, y1 + bh), None))
        return out


def _score_range(noise: Any) -> tuple[float, float]:
    """The false boxes' score range of a noise model ([graph.noise] false_positive_scores)."""
    lo, hi = getattr(noise, "false_positive_scores", (0.3, 0.7))
    return float(lo), float(hi)


# --------------------------------------------------------------------------------- precomputed


class PrecomputedDetector:
    """Detections read from a JSON Lines file, one line per image (format: docs/detections.md)."""

    name = "precomputed"

    def __init__(self, path: Path, classes: Sequence[str] = ()) -> None:
        self.path = Path(path)
        self.classes = set(classes)
        self.index: dict[tuple[str, str, int], list[Detection]] = {}
        if not self.path.is_file():
            raise DetectorError(f"{self.path}: [graph] detections_file not found; write it or fix the path")
        with open(self.path, encoding="utf-8") as fh:
            for n, line in enumerate(fh, start=1):
                if not line.strip():
                    continue
                key, dets = self._parse(line, n)
                if key in self.index:
                    raise DetectorError(f"{self.path}:{n}: a second line for episode '{key[0]}' camera '{key[1]}' "
                                        f"stamp_ns {key[2]}; keep one line per image")
                self.index[key] = dets

    def _parse(self, line: str, n: int) -> tuple[tuple[str, str, int], list[Detection]]:
        where = f"{self.path}:{n}"
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as err:
            raise DetectorError(f"{where}: not valid JSON ({err.msg}); one JSON object per line") from err
        if not isinstance(rec, dict):
            raise DetectorError(f"{where}: expected a JSON object per line")
        for key, tp in (("episode", str), ("camera", str), ("stamp_ns", int), ("detections", list)):
            if not isinstance(rec.get(key), tp) or isinstance(rec.get(key), bool):
                raise DetectorError(f"{where}: key '{key}' missing or not a {tp.__name__}")
        dets = []
        for k, d in enumerate(rec["detections"]):
            dw = f"{where}: detections[{k}]"
            if not isinstance(d, dict) or not isinstance(d.get("label"), str):
                raise DetectorError(f"{dw}: needs a string 'label'")
            score = d.get("score", 1.0)
            bbox = d.get("bbox")
            if isinstance(score, bool) or not isinstance(score, int | float):
                raise DetectorError(f"{dw}: 'score' must be a number")
            if (not isinstance(bbox, list) or len(bbox) != 4
                    or not all(isinstance(b, int | float) and not isinstance(b, bool) for b in bbox)):
                raise DetectorError(f"{dw}: 'bbox' must be [x1, y1, x2, y2] in pixels")
            x1, y1, x2, y2 = (float(b) for b in bbox)
            if not (x2 > x1 and y2 > y1):
                raise DetectorError(f"{dw}: 'bbox' {bbox} needs x2 > x1 and y2 > y1 (pixel corners)")
            if self.classes and d["label"] not in self.classes:
                continue
            dets.append(Detection(d["label"], float(score), (x1, y1, x2, y2), None))
        return (rec["episode"], rec["camera"], int(rec["stamp_ns"])), dets

    def covers(self, episode: str, camera: str) -> bool:
        return any(k[0] == episode and k[1] == camera for k in self.index)

    def detect(self, image: DetectorInput) -> list[Detection]:
        dets = self.index.get((image.episode, image.camera, int(image.stamp_ns)), [])
        return [Detection(d.label, d.score, clip_box(d.bbox, image.width, image.height), None) for d in dets]


# --------------------------------------------------------------------------------- yolo-world


class YoloWorldDetector:
    """ultralytics YOLO-World with a local weights file (``[graph] weights``) and ``set_classes``."""

    name = "yolo-world"

    def __init__(self, weights: Path, classes: Sequence[str], min_score: float = 0.0) -> None:
        self.weights = Path(weights)
        self.classes = list(classes)
        if not self.classes:
            raise DetectorError("[graph] classes is empty; YOLO-World needs the object names as prompts")
        if not str(weights) or not self.weights.is_file():
            raise DetectorError(
                f"{self.weights}: [graph] weights file not found; download a YOLO-World checkpoint (e.g. "
                f"yolov8s-worldv2.pt) on a machine with network access and point [graph] weights at it"
            )
        try:
            from ultralytics import YOLOWorld
        except ImportError as err:
            raise MissingExtraError("ultralytics", "yolo", "the yolo-world detector") from err
        try:
            self.model = YOLOWorld(str(self.weights))
            self.model.set_classes(self.classes)
        except Exception as err:  # a corrupt or foreign checkpoint
            raise DetectorError(f"{self.weights}: cannot load as YOLO-World weights ({err})") from err
        self.min_score = min_score

    def detect(self, image: DetectorInput) -> list[Detection]:
        if image.rgb is None:
            return []
        bgr = np.ascontiguousarray(image.rgb()[..., ::-1])
        (result,) = self.model.predict(bgr, verbose=False, conf=max(self.min_score, 0.001))
        boxes = result.boxes
        xyxy = boxes.xyxy.cpu().numpy()
        conf = boxes.conf.cpu().numpy()
        cls = boxes.cls.cpu().numpy().astype(int)
        names = result.names
        return [
            Detection(str(names[int(c)]), float(s), (float(b[0]), float(b[1]), float(b[2]), float(b[3])), None)
            for b, s, c in zip(xyxy, conf, cls, strict=True)
        ]


# --------------------------------------------------------------------------------- factory


def segmentation_labels(metadata: dict[str, Any]) -> dict[int, str]:
    """``{id: label}`` of the simulator's episode metadata (ingest/metadata.json ``sim``)."""
    sim = metadata.get("sim", metadata) or {}
    raw = sim.get("segmentation_labels") or {}
    return {int(k): str(v) for k, v in raw.items()}


def make_detector(cfg: Any, metadata: dict[str, Any], episode: str, where: str = "metadata.json") -> Detector:
    """The detector of ``[graph] detector`` for one episode."""
    g = cfg.graph
    if g.detector == "sim":
        labels = segmentation_labels(metadata)
        if not labels:
            raise DetectorError(
                f"{where}: no segmentation_labels in the episode metadata; [graph] detector = 'sim' works on "
                f"simulated logs only; use 'precomputed' or 'yolo-world' for real data"
            )
        return SimDetector(labels, g.classes, g.noise, episode, where)
    if g.detector == "precomputed":
        det = PrecomputedDetector(cfg.resolve(g.detections_file), g.classes)
        if not det.covers(episode, g.camera):
            raise DetectorError(
                f"{det.path}: no line for episode '{episode}' camera '{g.camera}'; the episode id is the log's "
                f"file stem"
            )
        return det
    if g.detector == "yolo-world":
        return YoloWorldDetector(cfg.resolve(g.weights) if g.weights else Path(""), g.classes, g.min_score)
    raise DetectorError(f"[graph] detector: unknown back-end '{g.detector}'")  # pragma: no cover - config checks
