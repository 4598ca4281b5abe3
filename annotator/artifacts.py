"""The stage artifacts of a work folder: one home for their file names, metadata keys and readers.

Every module that reads or writes a stage's output (the stages, ``perception/``, ``cot/``, ``view/``,
the shard builder, ``validate``) names the files through these constants and reads the tables
through these readers, so a file name or a schema check exists once.

```
<episode>/ingest/streams/<stream>.parquet   stream_path(work, episode, stream)
<episode>/ingest/camera_info.json           CAMERA_INFO_FILE
<episode>/ingest/tf_static.json             TF_STATIC_FILE
<episode>/ingest/metadata.json              METADATA_FILE (LOG_PAYLOADS_KEY, SOURCE_FINGERPRINT_KEY)
<episode>/align/frames.parquet              FRAMES_FILE (schema align_frames; META_ALIGN), read_frames
<episode>/align/report.json                 REPORT_FILE
<episode>/graph/graph.parquet               GRAPH_FILE (schema graph; META_GRAPH), graph_schema, read_graph
<episode>/graph/calibration.json            CALIBRATION_FILE
<episode>/cot/cot.parquet                   COT_FILE (schema cot)
```
The stage tables are written with ``write_table``. The folder layout around them (markers, status,
logs, temporaries) is ``workdir.Workdir``'s.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from annotator.errors import SchemaError
from annotator.workdir import DONE, Workdir, read_json

if TYPE_CHECKING:
    import numpy as np
    import pyarrow as pa

    from annotator.sources.payloads import LogPayloads

# ingest
STREAMS_DIR = "streams"
CAMERA_INFO_FILE = "camera_info.json"
# camera_info.json's key of a camera's depth CameraInfo ([cameras.<name>] depth_info): "<name>.depth".
DEPTH_INFO_SUFFIX = "depth"
TF_STATIC_FILE = "tf_static.json"
METADATA_FILE = "metadata.json"
# metadata.json: the image streams whose tables index the log (payloads read from it), and the log's
# fingerprint at ingest (sources.fingerprint.log_fingerprint)
LOG_PAYLOADS_KEY = "log_payloads"
SOURCE_FINGERPRINT_KEY = "source_fingerprint"
# align
FRAMES_FILE = "frames.parquet"
REPORT_FILE = "report.json"
META_ALIGN = b"graphcot.align"  # schema metadata key of the frame table: the alignment's JSON parameters
# graph
GRAPH_FILE = "graph.parquet"
CALIBRATION_FILE = "calibration.json"
META_GRAPH = b"graphcot.graph"  # schema metadata key of the graph table: camera, detector, depth mode, ...
# cot
COT_FILE = "cot.parquet"


def stream_path(work: Workdir, episode: str, stream: str) -> Path:
    """``ingest/streams/<stream>.parquet`` of ``episode`` (``stream``: e.g. ``head.rgb``, ``joint_state``)."""
    return work.stage_dir(episode, "ingest") / STREAMS_DIR / f"{stream}.parquet"


def read_optional_json(path: Path, default: Any) -> Any:
    """A JSON file of the work folder, or ``default`` when it is absent (optional ingest outputs)."""
    return read_json(path) if path.is_file() else default


def _read_checked(path: Path, name: str, stage: str) -> pa.Table:
    import pyarrow.parquet as pq

    from annotator.schemas import SCHEMA_NAME_KEY, SCHEMA_VERSION_KEY, check_table, schema, version

    table = pq.read_table(path)
    meta = table.schema.metadata or {}
    if meta.get(SCHEMA_NAME_KEY) != name.encode() or meta.get(SCHEMA_VERSION_KEY) != str(version(name)).encode():
        article = "an" if name[0] in "aeiou" else "a"
        raise SchemaError(f"{path}: not {article} {name} table of version {version(name)}; "
                          f"rerun 'annotate {stage} --force'")
    check_table(table, schema(name), str(path))
    return table


def write_table(path: Path, table: pa.Table) -> None:
    """Write a stage table (frames, graph, cot) the one way they are written: zstd, pyarrow's defaults
    otherwise (deterministic: the same table gives the same bytes). ``path`` is inside the stage's
    temporary folder (``Workdir.stage_output``), so no half-written file is ever seen."""
    import pyarrow.parquet as pq

    pq.write_table(table, path, compression="zstd")


def read_frames(path: Path) -> pa.Table:
    """Read an ``align/frames.parquet`` and check its schema name, version and fixed columns."""
    return _read_checked(path, "align_frames", "align")


def frame_meta(table: pa.Table) -> dict[str, Any]:
    """The alignment metadata (clock, reference, tolerance_ns, joints, block_k, ...) of a frame table."""
    raw = (table.schema.metadata or {}).get(META_ALIGN)
    return json.loads(raw) if raw else {}


def graph_schema(meta: dict[str, Any]) -> pa.Schema:
    """The graph table's schema with the stage's parameters ``meta`` under META_GRAPH."""
    from annotator.schemas import schema

    base = schema("graph")
    md = dict(base.metadata or {})
    md[META_GRAPH] = json.dumps(meta, sort_keys=True).encode()
    return base.with_metadata(md)


def read_graph(path: Path) -> pa.Table:
    """Read a ``graph/graph.parquet`` and check its schema name, version and columns."""
    return _read_checked(path, "graph", "graph")


# ----------------------------------------------------------------------------- payloads in the log


def log_payload_streams(ingest_dir: Path) -> set[str]:
    """The image streams of an episode whose tables index the log (their payloads are read from it)."""
    md = read_optional_json(ingest_dir / METADATA_FILE, {})
    return set(md.get(LOG_PAYLOADS_KEY) or ())


def stream_topic(cfg: Any, stream: str) -> str:
    """The (normalised) log topic of image stream ``<camera>.<kind>``."""
    from annotator.sources import normalize_topic

    camera, _, kind = stream.rpartition(".")
    return normalize_topic(getattr(cfg.cameras[camera], kind))


def open_log_payloads(ingest_dir: Path, cfg: Any, wanted: dict[str, np.ndarray]) -> LogPayloads:
    """``LogPayloads`` of the episode whose ingest output is ``ingest_dir``, for the rows ``wanted`` of its
    image streams (the log and its fingerprint from ``metadata.json``, its identity from the ingest marker;
    checked here)."""
    from annotator.errors import WorkdirError
    from annotator.sources.payloads import LogPayloads, StreamIndex

    md_path = ingest_dir / METADATA_FILE
    md = read_optional_json(md_path, {})
    if not md.get("source_log"):
        raise WorkdirError(f"{md_path}: no source_log; rerun 'annotate ingest --force'")
    indexes = [
        StreamIndex.read(ingest_dir / STREAMS_DIR / f"{s}.parquet", s, stream_topic(cfg, s)) for s in wanted
    ]
    done = read_optional_json(ingest_dir / DONE, {})  # the marker's log identity (sources.digest)
    return LogPayloads(Path(md["source_log"]), indexes, wanted, md.get(SOURCE_FINGERPRINT_KEY),
                       identity=done.get("source") if isinstance(done, dict) else None)


def payload_values(ingest_dir: Path, cfg: Any, stream: str, data: Any, rows: np.ndarray) -> list[Any]:
    """The payloads (bytes) of ``rows`` of an image stream: ``data`` (the table's column taken at ``rows``)
    where the table keeps them, read from the log where it is an index of it."""
    import numpy as np

    values = data.to_pylist()
    missing = [i for i, v in enumerate(values) if v is None and rows[i] >= 0]
    if missing:
        with open_log_payloads(ingest_dir, cfg, {stream: np.asarray(rows)[missing]}) as lp:
            for i in missing:
                values[i] = lp.get(stream, int(rows[i])).tobytes()
    return values
