"""What the graph stage keeps of a detector's boxes: the classes, clipped boxes, per-class score
thresholds and non-maximum suppression of duplicates of one label (``[graph]`` classes, min_score,
min_scores, nms_iou)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from annotator.perception.detectors import Detection, clip_box


def iou(a: Sequence[float], b: np.ndarray) -> np.ndarray:
    """Intersection over union of box ``a`` with each row of ``b`` (N, 4)."""
    ix = np.clip(np.minimum(a[2], b[:, 2]) - np.maximum(a[0], b[:, 0]), 0.0, None)
    iy = np.clip(np.minimum(a[3], b[:, 3]) - np.maximum(a[1], b[:, 1]), 0.0, None)
    inter = ix * iy
    area_a = (a[2] - a[0]) * (a[3] - a[1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(inter > 0, inter / (area_a + area_b - inter), 0.0)


def filter_detections(dets: Sequence[Detection], width: int, height: int, classes: Sequence[str] = (),
                      min_score: float = 0.0, min_scores: Mapping[str, float] | None = None,
                      nms_iou: float = 1.0) -> tuple[list[Detection], dict[str, int]]:
    """The detections kept, in the detector's order, and how many each rule dropped.

    Only ``classes`` (all when empty); boxes clipped to the image (``width`` x ``height``; 0: as given),
    those left without area dropped; a score below the label's threshold (``min_scores``, else
    ``min_score``) dropped; of boxes of one label overlapping by IoU > ``nms_iou``, the higher score
    stays (ties: the earlier). ``nms_iou >= 1`` keeps duplicates.
    """
    wanted = set(classes)
    thresholds = dict(min_scores or {})
    dropped = {"class": 0, "outside": 0, "score": 0, "duplicate": 0}
    kept: list[Detection] = []
    for d in dets:
        if wanted and d.label not in wanted:
            dropped["class"] += 1
            continue
        if width > 0 and height > 0:
            box = clip_box(d.bbox, width, height)
            if not (box[2] > box[0] and box[3] > box[1]):
                dropped["outside"] += 1
                continue
            if box != tuple(d.bbox):
                d = replace(d, bbox=box)
        if d.score < thresholds.get(d.label, min_score):
            dropped["score"] += 1
            continue
        kept.append(d)
    if nms_iou >= 1.0 or len(kept) < 2:
        return kept, dropped
    boxes = np.array([d.bbox for d in kept], dtype=np.float64)
    scores = np.array([d.score for d in kept], dtype=np.float64)
    labels = [d.label for d in kept]
    alive = np.ones(len(kept), dtype=bool)
    for i in sorted(range(len(kept)), key=lambda k: (-scores[k], k)):
        if not alive[i]:
            continue
        same = np.array([alive[j] and j != i and labels[j] == labels[i] for j in range(len(kept))])
        if same.any():
            over = same & (iou(boxes[i], boxes) > nms_iou)
            alive[over] = False
    dropped["duplicate"] = int((~alive).sum())
    return [d for d, a in zip(kept, alive, strict=True) if a], dropped
