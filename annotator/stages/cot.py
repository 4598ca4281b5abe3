"""The cot stage: graph + frames (+ the head image for a VLM) -> cot/cot.parquet, one row per frame.

Reads ``graph/graph.parquet`` and ``align/frames.parquet`` (and, for ``[cot] generator = "openai"``,
``ingest/streams/<graph camera>.rgb.parquet``); writes ``cot/cot.parquet`` (schema ``cot``: frame_index,
text, json, clamped, generator). The simulator's truth is never read. See ``annotator/cot``.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

from annotator import artifacts
from annotator.config import PipelineConfig
from annotator.errors import GeneratorError, WorkdirError
from annotator.workdir import Workdir

VLM_CACHE = ("cache", "vlm")


def run(episode: str, cfg: PipelineConfig, work: Workdir) -> dict[str, Any]:
    import pyarrow as pa

    from annotator import schemas
    from annotator.cot.build import analyse, build_record, template_language
    from annotator.cot.inputs import load_inputs
    from annotator.cot.render import render_text
    from annotator.cot.template import Phraser

    graph_dir = work.require(episode, "graph")
    align_dir = work.require(episode, "align")
    cfg = _with_instruction(cfg, work, episode)
    frames_path = align_dir / artifacts.FRAMES_FILE
    inputs = load_inputs(episode, graph_dir / artifacts.GRAPH_FILE, frames_path, cfg)
    if inputs.n_frames == 0:
        raise WorkdirError(f"{graph_dir / artifacts.GRAPH_FILE}: no frames; rerun 'annotate graph --force'")
    an = analyse(inputs, cfg)
    langs = [template_language(inputs, cfg, an, t) for t in range(inputs.n_frames)]
    vlm_stats: dict[str, Any] = {}
    if cfg.cot.generator == "openai":
        langs, vlm_stats = _vlm(episode, cfg, work, frames_path, langs, an.feasibility.status != "full")

    records = [build_record(inputs, cfg, an, t, lang) for t, lang in enumerate(langs)]
    texts = [render_text(r, inputs.arms, Phraser(cfg.cot.seed, episode, r.frame_index)) for r in records]
    table = pa.table(
        {
            "frame_index": pa.array([r.frame_index for r in records], pa.int64()),
            "text": pa.array(texts, pa.string()),
            "json": pa.array([r.to_json() for r in records], pa.string()),
            "clamped": pa.array([r.clamped for r in records], pa.bool_()),
            "generator": pa.array([r.generator for r in records], pa.string()),
        },
        schema=schemas.schema("cot"),
    )
    with work.stage_output(episode, "cot") as tmp:
        artifacts.write_table(tmp / artifacts.COT_FILE, table)

    gens = Counter(r.generator for r in records)
    feas = an.feasibility
    stats: dict[str, Any] = {
        "frames": len(records),
        "clamped": sum(r.clamped for r in records),
        "generator": cfg.cot.generator,
        "generators": dict(sorted(gens.items())),
        "fallbacks": gens.get("template", 0) if cfg.cot.generator == "openai" else 0,
        "feasibility": feas.status,
        "targets_present": list(feas.targets_present),
        "targets_missing": list(feas.targets_missing),
        "grasps": len(an.events),
        "grasps_unmatched": sum(e.label is None for e in an.events),
        "assignments": an.assignments(),
        "arm_fallbacks": len({s.target for s in an.plan if s.fallback}),
        **vlm_stats,
    }
    return stats


def _with_instruction(cfg: PipelineConfig, work: Workdir, episode: str) -> PipelineConfig:
    """``[cot] instruction``, else the episode metadata's (a LeRobot episode's task; what the shards'
    ``task`` is too)."""
    import dataclasses
    import json

    if cfg.cot.instruction:
        return cfg
    path = work.stage_dir(episode, "ingest") / artifacts.METADATA_FILE
    try:
        sim = json.loads(path.read_text(encoding="utf-8")).get("sim") or {}
    except (OSError, json.JSONDecodeError):
        return cfg
    text = str(sim.get("instruction", "")) if isinstance(sim, dict) else ""
    return dataclasses.replace(cfg, cot=dataclasses.replace(cfg.cot, instruction=text)) if text else cfg


def _vlm(episode: str, cfg: PipelineConfig, work: Workdir, frames_path: Path, template: list[Any],
         feedback_needed: bool) -> tuple[list[Any], dict[str, Any]]:
    """Ask the VLM for the keyframes' scene descriptions (and the feedback once); template fallback."""
    from annotator.cot.build import vlm_keyframes, vlm_languages
    from annotator.cot.vlm import VlmClient, VlmRequest

    oc = cfg.cot.openai
    images = _head_images(episode, cfg, work, frames_path, len(template))
    fill = {"destination": cfg.cot.destination, "instruction": cfg.cot.instruction}
    keys = vlm_keyframes(len(template), oc.stride)
    reqs, slots = [], []
    for k in keys:
        if images[k] is not None:
            data, media = images[k]  # type: ignore[misc]
            reqs.append(VlmRequest(oc.scene_prompt.format(**fill), data, media))
            slots.append(k)
    fb_req = None
    if feedback_needed:
        first = next((img for img in images if img is not None), None)
        if first is not None:
            fb_req = VlmRequest(oc.feedback_prompt.format(**fill), first[0], first[1])
    client = VlmClient(oc, work.root.joinpath(*VLM_CACHE), where=f"{cfg.source}: [cot.openai]")
    answers = client.answer_all(reqs + ([fb_req] if fb_req else []))
    scenes: dict[int, str | None] = {k: None for k in keys}
    scenes.update(zip(slots, answers[: len(slots)], strict=True))
    feedback = answers[-1] if fb_req else None
    langs = vlm_languages(template, oc.stride, scenes, feedback, feedback_needed)
    c = client.counters
    return langs, {"vlm_requests": c.requests, "vlm_cache_hits": c.cache_hits, "vlm_malformed": c.malformed,
                   "vlm_keyframes": len(keys)}


def _head_images(episode: str, cfg: PipelineConfig, work: Workdir, frames_path: Path,
                 n: int) -> list[tuple[bytes, str] | None]:
    """Per frame the graph camera's image as (bytes, media type), the nearest earlier one for a frame
    without its own image, None before the first."""
    import pyarrow.parquet as pq

    cam = cfg.graph.camera
    work.require(episode, "ingest")
    stream = artifacts.stream_path(work, episode, f"{cam}.rgb")
    col = f"{cam}.rgb.row"
    frames = pq.read_table(frames_path, columns=[col]) if col in pq.read_schema(frames_path).names else None
    if frames is None or not stream.is_file():
        raise GeneratorError(
            f"{frames_path}: no '{col}' column or {stream} missing; the openai generator needs the {cam} "
            f"camera's images ([graph] camera)"
        )
    rows = frames.column(col).to_pylist()[:n]
    table = pq.read_table(stream, columns=["encoding", "width", "height", "step", "data"])
    if table.column("data").null_count:  # an index of the log: the keyframes' images from it
        import numpy as np
        import pyarrow as pa

        from annotator.artifacts import payload_values

        used = np.array(sorted({int(r) for r in rows if r is not None}), dtype=np.int64)
        got = payload_values(stream.parent.parent, cfg, f"{cam}.rgb", table.column("data").take(pa.array(used)), used)
        data = [None] * table.num_rows
        for r, v in zip(used.tolist(), got, strict=True):
            data[r] = v
        table = table.set_column(table.schema.get_field_index("data"), "data", pa.array(data, pa.binary()))
    cache: dict[int, tuple[bytes, str]] = {}
    out: list[tuple[bytes, str] | None] = []
    prev: tuple[bytes, str] | None = None
    for r in rows:
        if r is not None:
            r = int(r)
            if r not in cache:
                cache[r] = _encoded(table, r, stream)
            prev = cache[r]
        out.append(prev)
    return out


def _encoded(table: Any, row: int, where: Path) -> tuple[bytes, str]:
    """The image as sent: JPEG/PNG bytes as logged, raw images encoded to JPEG."""
    enc = str(table.column("encoding")[row].as_py()).lower()
    data = table.column("data")[row].as_py()
    if enc in ("jpeg", "jpg"):
        return data, "image/jpeg"
    if enc == "png":
        return data, "image/png"
    import cv2
    import numpy as np

    w, h = int(table.column("width")[row].as_py()), int(table.column("height")[row].as_py())
    step = int(table.column("step")[row].as_py())
    channels = {"rgb8": 3, "bgr8": 3, "mono8": 1}.get(enc)
    if channels is None:
        raise GeneratorError(f"{where}: row {row} has encoding '{enc}', which the openai generator cannot send")
    img = np.frombuffer(data, np.uint8)[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    if enc == "rgb8":
        img = img[:, :, ::-1]
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img), [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise GeneratorError(f"{where}: row {row}: the image could not be encoded to JPEG")
    return buf.tobytes(), "image/jpeg"
