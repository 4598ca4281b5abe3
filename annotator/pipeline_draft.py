"""``annotate inspect --pipeline-draft FILE``: a pipeline TOML guessed from what the logs hold.

``draft_pipeline(surveys)`` writes the format of ``pipelines/README.md``, every value that was
guessed marked ``# GUESS:`` (with the evidence) and every value the logs cannot tell marked
``# TODO:``. What it reads from the first log (the others are checked for the same topics):

- cameras: image and CameraInfo topics grouped by topic prefix, the role words (``color``, ``depth``,
  ``image_raw``, ``compressed``, ``camera_info``, ``sensor_N``, ...) left out; depth by encoding or
  name; the frame from the colour image's header; a segmentation image (our simulator's) joins the
  camera with the same frame, a ``truth`` JointState the camera its path names;
- the [graph] camera and [align] reference: the camera with segmentation, else with depth, else one
  called head, else the first; the detector ``sim`` where that camera has segmentation;
- joints: the joint-state stream's names (a stream named ``*state*``, else the longest), less the
  joints that only ever repeat another (mimics); a JointState stream named ``*command*``/``*cmd*`` as
  the commands; ``state_max_gap_ms`` three joint periods (at least 20 ms; the default, 0, derives the same from the data);
- the base frame: the root of the tf_static tree; end effectors: the links the cameras hang from,
  other than the root (the wrist cameras' hands);
- the clock: ``header`` unless the reference camera's header stamps are zero.

The URDF, ``[graph] classes`` and ``[cot]`` (the task) are left for the user; ``[cot]`` is the last
section.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from annotator.errors import ConfigError
from annotator.inspect import IMAGE_TYPES, INFO_TYPE, JOINT_TYPE, TF_TYPES, LogSurvey, TopicSurvey

# Topic path components that say what a stream is, not which camera it belongs to.
ROLE_WORDS = re.compile(
    r"^(colou?r|rgb|depth|image\w*|compressed\w*|camera_info|info|data|raw|rect\w*|aligned_depth_to_\w+|"
    r"sensor_\d+|(colou?r|depth|infrared|fisheye)_\d+|segmentation|seg)$",
    re.IGNORECASE,
)
DEPTH_ENCODINGS = ("16UC1", "32FC1", "compresseddepth")
DEFAULT_STATE_GAP_MS = 20.0


@dataclass
class CameraGuess:
    name: str
    rgb: list[TopicSurvey] = field(default_factory=list)
    depth: list[TopicSurvey] = field(default_factory=list)
    info: list[TopicSurvey] = field(default_factory=list)
    segmentation: TopicSurvey | None = None
    truth: TopicSurvey | None = None

    @property
    def frame(self) -> str:
        for t in (*self.rgb, *self.info):
            if t.frame_id:
                return t.frame_id
        return ""


def camera_name(topic: str) -> str:
    """The camera a topic belongs to: its path less the role words (``/head/color/image_raw`` -> head)."""
    keep = [c for c in topic.strip("/").split("/") if c and not ROLE_WORDS.match(c)]
    name = re.sub(r"[^a-z0-9_]+", "_", "_".join(keep).lower()).strip("_")
    return name or "camera"


def _is_segmentation(t: TopicSurvey) -> bool:
    return any(w in ("segmentation", "seg") for w in t.topic.lower().strip("/").split("/"))


def _is_depth(t: TopicSurvey) -> bool:
    return t.encoding in DEPTH_ENCODINGS or "depth" in t.topic.lower()


def guess_cameras(s: LogSurvey) -> list[CameraGuess]:
    cams: dict[str, CameraGuess] = {}
    segs: list[TopicSurvey] = []
    for t in s.topics:
        if t.count == 0 or t.msgtype not in (*IMAGE_TYPES, INFO_TYPE):
            continue
        if t.msgtype != INFO_TYPE and _is_segmentation(t):
            segs.append(t)
            continue
        cam = cams.setdefault(camera_name(t.topic), CameraGuess(camera_name(t.topic)))
        if t.msgtype == INFO_TYPE:
            cam.info.append(t)
        elif _is_depth(t):
            cam.depth.append(t)
        else:
            cam.rgb.append(t)
    for cam in cams.values():  # CompressedImage first (it stays encoded), then by name
        cam.rgb.sort(key=lambda t: (t.msgtype != "sensor_msgs/msg/CompressedImage", t.topic))
        cam.info.sort(key=lambda t: ("depth" in t.topic.lower(), t.topic))
    out = [c for _n, c in sorted(cams.items()) if c.rgb]
    for seg in segs:
        match = [c for c in out if c.frame and c.frame == seg.frame_id]
        if len(match) == 1 and match[0].segmentation is None:
            match[0].segmentation = seg
    for t in s.by_type(JOINT_TYPE):
        parts = t.topic.lower().strip("/").split("/")
        if "truth" in parts:
            match = [c for c in out if c.name in parts]
            if len(match) == 1:
                match[0].truth = t
    return out


def _graph_camera(cams: Sequence[CameraGuess]) -> CameraGuess | None:
    if not cams:
        return None
    return min(
        cams, key=lambda c: (c.segmentation is None, not c.depth, "head" not in c.name, c.name)
    )


def _joint_streams(s: LogSurvey) -> tuple[TopicSurvey | None, TopicSurvey | None]:
    joints = [t for t in s.by_type(JOINT_TYPE) if t.count and "truth" not in t.topic.lower().split("/")]
    commands = [t for t in joints if re.search(r"command|cmd", t.topic, re.IGNORECASE)]
    states = [t for t in joints if t not in commands]
    named = [t for t in states if "state" in t.topic.lower()]
    pick = named or states
    state = max(pick, key=lambda t: (len(t.joint_names), t.count)) if pick else None
    command = next((c for c in commands if state is not None and set(c.joint_names) == set(state.joint_names)), None)
    return state, command


def _tf_tree(s: LogSurvey) -> tuple[dict[str, str], TopicSurvey | None]:
    """({child: parent}, the tf_static topic) from the static transforms (all tf when none is static)."""
    static = [t for t in s.by_type(*TF_TYPES) if "static" in t.topic.lower() and t.count]
    parent: dict[str, str] = {}
    for t in static or s.by_type(*TF_TYPES):
        for p, c in t.transforms:
            parent.setdefault(c, p)
    return parent, (static[0] if static else None)


def _root(parent: dict[str, str], frame: str) -> str:
    seen = {frame}
    while frame in parent and parent[frame] not in seen:
        frame = parent[frame]
        seen.add(frame)
    return frame


def _q(text: str) -> str:
    return json.dumps(text)


def _list(items: Sequence[str], indent: str = "  ", width: int = 100) -> str:
    if not items:
        return "[]"
    lines, cur = [], indent
    for item in items:
        piece = _q(item) + ", "
        if len(cur) + len(piece) > width and cur.strip():
            lines.append(cur.rstrip())
            cur = indent
        cur += piece
    lines.append(cur.rstrip().rstrip(","))
    return "[\n" + "\n".join(lines) + "\n]"


def draft_pipeline(surveys: Sequence[LogSurvey]) -> str:
    """The pipeline TOML drafted from ``surveys`` (the first log's topics; the others checked)."""
    if not surveys:
        raise ValueError("draft_pipeline needs at least one log")
    s = surveys[0]
    cams = guess_cameras(s)
    gcam = _graph_camera(cams)
    state, command = _joint_streams(s)
    parent, tf_topic = _tf_tree(s)
    used: list[str] = []
    out: list[str] = [
        f"# Drafted by 'annotate inspect' from {s.path}" + (f" and {len(surveys) - 1} more log(s)" if len(surveys) > 1 else ""),
        "# GUESS: values read from the log that you should check; TODO: values the log cannot tell.",
        "# The keys are documented in pipelines/README.md.",
        f"name = {_q(s.path.stem)}",
        "",
        "[robot]",
        'urdf = "TODO.urdf"  # TODO: the robot\'s URDF (relative to this file)',
    ]
    # ---- robot
    frames = [c.frame for c in cams if c.frame]
    roots = sorted({_root(parent, f) for f in frames if f in parent})
    based = [r for r in roots if "base" in r.lower()]
    base = based[0] if len(based) == 1 else (_root(parent, gcam.frame) if gcam and gcam.frame in parent else "")
    if base:
        why = "the tf_static root named like a base" if based else "the tf_static root of the [graph] camera"
        out.append(f"base_frame = {_q(base)}  # GUESS: {why}" + (f" (roots: {', '.join(roots)})" if len(roots) > 1 else ""))
    else:
        out.append('base_frame = "base_link"  # TODO: the robot base frame (no tf_static mounts in the log)')
    if state is not None:
        mimics = _mimics(s, state)
        joints = [j for j in state.joint_names if j not in mimics]
        note = f"; left out, as they only repeat another joint: {', '.join(sorted(mimics))}" if mimics else ""
        out.append(f"# GUESS: the joints of {state.topic}, in its order{note}")
        out.append(f"joints = {_list(joints)}")
    else:
        out.append("joints = []  # TODO: no sensor_msgs/JointState topic in the log; list the URDF joints")
    ees = sorted({parent[f] for f in frames if f in parent and parent[f] != base})
    if ees:
        out.append(f"end_effectors = {_list(ees)}  # GUESS: the links the cameras hang from; use the tool frames if the URDF has them")
    else:
        out.append("end_effectors = []  # TODO: one end-effector link per arm")
    # ---- cameras
    if not cams:
        out += ["", "# TODO: no colour image topic in the log: add [cameras.<name>] with rgb, info and frame"]
    for cam in cams:
        out += ["", f"[cameras.{cam.name}]"]
        rgb = cam.rgb[0]
        used.append(rgb.topic)
        alt = f"; also colour: {', '.join(t.topic for t in cam.rgb[1:])}" if len(cam.rgb) > 1 else ""
        out.append(f"rgb = {_q(rgb.topic)}  # GUESS: {rgb.image or rgb.msgtype}{alt}")
        if cam.depth:
            d = cam.depth[0]
            used.append(d.topic)
            out.append(f"depth = {_q(d.topic)}  # GUESS: {d.image}")
            if d.width and rgb.width and (d.width, d.height) != (rgb.width, rgb.height):
                out.append(f"# NOTE: depth is {d.width}x{d.height}, colour {rgb.width}x{rgb.height}: not registered to colour")
        colour_info = [t for t in cam.info if "depth" not in t.topic.lower()] or cam.info
        if colour_info:
            info = colour_info[0]
            out.append(f"info = {_q(info.topic)}  # GUESS: {info.image}")
            for other in cam.info:
                if other is not info:
                    out.append(f"# NOTE: also CameraInfo {other.topic} ({other.image}, frame {other.frame_id or '-'})")
                    if other.image != info.image and cam.depth:
                        out.append(f"depth_info = {_q(other.topic)}  # GUESS: the depth stream has intrinsics of its "
                                   "own (not registered to colour)")
                        if other.frame_id and cam.frame and other.frame_id != cam.frame:
                            out.append(f"depth_frame = {_q(other.frame_id)}  # GUESS: the frame_id of {other.topic}")
        else:
            out.append("# TODO: no CameraInfo in the log: give intrinsics = [fx, fy, cx, cy]")
        if cam.frame:
            out.append(f"frame = {_q(cam.frame)}  # GUESS: the header frame_id of {rgb.topic}")
        else:
            out.append(f'frame = "TODO_optical_frame"  # TODO: {rgb.topic} has no frame_id; the optical frame')
        if cam.depth and cam.depth[0].encoding in ("16UC1", "mono16"):
            out.append("depth_scale = 0.001  # GUESS: 16-bit depth in millimetres")
        if cam.segmentation is not None and cam is gcam:
            used.append(cam.segmentation.topic)
            out.append(f"segmentation = {_q(cam.segmentation.topic)}  # GUESS: simulator instance ids ({cam.segmentation.image})")
        if cam.truth is not None:
            used.append(cam.truth.topic)
            out.append(f"truth = {_q(cam.truth.topic)}  # GUESS: simulator render truth")
    # ---- streams
    out += ["", "[streams]"]
    if state is not None:
        used.append(state.topic)
        out.append(f"joint_state = {_q(state.topic)}  # GUESS: {len(state.joint_names)} joints at {_rate(state)}")
    else:
        out.append('joint_state = "TODO"  # TODO: the joint-state topic (sensor_msgs/JointState)')
    if command is not None:
        used.append(command.topic)
        out.append(f"joint_command = {_q(command.topic)}  # GUESS: the same joints at {_rate(command)}")
    out.append(f"tf_static = {_q(tf_topic.topic if tf_topic else '')}" + ("  # GUESS" if tf_topic else "  # none in the log"))
    ref = gcam.rgb[0] if gcam is not None else None
    zero = ref is not None and (ref.first_stamp_ns in (None, 0))
    offset = f"; header - log time = {ref.offset_ns / 1e6:+.1f} ms (median)" if ref is not None and ref.offset_ns is not None else ""
    out.append(f'clock = "{"log" if zero else "header"}"  # GUESS: {"the header stamps are zero" if zero else "header stamps present"}{offset}')
    meta = [t for t in s.by_type("std_msgs/msg/String") if "metadata" in t.topic.lower() and t.count]
    out.append(f"metadata = {_q(meta[0].topic if meta else '')}" + ("  # GUESS: JSON episode metadata" if meta else ""))
    poses = [t for t in s.by_type("geometry_msgs/msg/PoseArray") if "truth" in t.topic.lower() and t.count]
    if poses:
        used.append(poses[0].topic)
        out.append(f"truth_object_poses = {_q(poses[0].topic)}  # GUESS: simulator object truth")
    # ---- align, graph
    out += ["", "[align]"]
    if gcam is not None:
        out.append(f"reference = {_q(gcam.name)}  # GUESS: the [graph] camera")
    if state is not None and state.rate_hz:
        period = 1000.0 / state.rate_hz
        gap = max(DEFAULT_STATE_GAP_MS, round(3 * period, 1))
        out.append(f"state_max_gap_ms = {gap}  # GUESS: three periods of {state.topic} ({period:.1f} ms), at least 20")
    out += ["", "[graph]"]
    if gcam is not None and gcam.segmentation is not None:
        out.append('detector = "sim"  # GUESS: the camera has simulator segmentation')
    else:
        out.append('detector = "yolo-world"  # TODO: or "precomputed" with detections_file')
        out.append('weights = ""  # TODO: the local YOLO-World weights file')
    labels = _sim_labels(s)
    hint = f" (the simulator's labels: {', '.join(labels)})" if labels else ""
    out.append(f"classes = []  # TODO: the object classes of the task{hint}")
    if gcam is not None:
        out.append(f"camera = {_q(gcam.name)}  # GUESS: " + ("it has segmentation and depth" if gcam.segmentation else "it has depth" if gcam.depth else "the only colour camera"))
        if not gcam.depth:
            out.append('depth = "plane"  # GUESS: the camera has no depth: objects are placed on their support surface')
            out.append("# support_z_m = 0.75  # TODO: the height (m) of the table top in the base frame, then uncomment")
    out += [
        "",
        "[cot]",
        "# TODO: the task: what the robot is told, where things go, which objects satisfy it and why",
        'instruction = ""',
        'destination = "plate"',
        "targets = []  # e.g. [{ label = \"fish\", attributes = [\"river food\"] }]",
    ]
    missing = _missing_elsewhere(surveys, used)
    if missing:
        out.insert(3, "# NOTE: " + "; ".join(f"{log} lacks {', '.join(ts)}" for log, ts in missing))
    return "\n".join(out) + "\n"


def check_target(path: Path, force: bool) -> None:
    """ConfigError where the draft would overwrite a file (without ``force``)."""
    if path.exists() and not force:
        raise ConfigError(f"{path}: already exists; pass another --pipeline-draft path or --force")


def write_draft(surveys: Sequence[LogSurvey], path: Path, force: bool = False) -> None:
    """Write the draft through a temporary file and a rename."""
    from annotator.workdir import atomic_write_bytes

    check_target(path, force)
    try:
        atomic_write_bytes(path, draft_pipeline(surveys).encode())
    except OSError as err:
        raise ConfigError(f"{path}: cannot write the pipeline draft ({err.strerror}); pass another path") from err


def _rate(t: TopicSurvey) -> str:
    return f"{t.rate_hz:.1f} Hz" if t.rate_hz else "an unknown rate"


def _mimics(s: LogSurvey, state: TopicSurvey) -> set[str]:
    """Joints that only repeat another in any JointState stream with the same names (commands show it
    where measured mimics jitter)."""
    names = set(state.joint_names)
    return {j for t in s.by_type(JOINT_TYPE) if set(t.joint_names) == names for j, _of in t.repeats}


def _sim_labels(s: LogSurvey) -> list[str]:
    """Our simulator's object labels, from its episode metadata (MCAP record or String topic)."""
    texts = [s.metadata.get("episode", {}).get("json", "")]
    texts += [t.text for t in s.by_type("std_msgs/msg/String") if "metadata" in t.topic.lower()]
    for text in texts:
        try:
            labels = json.loads(text or "{}").get("segmentation_labels", {})
        except (ValueError, AttributeError):
            continue
        if isinstance(labels, dict) and labels:
            return sorted({str(v) for v in labels.values() if not str(v).endswith("gripper")})
    return []


def _missing_elsewhere(surveys: Sequence[LogSurvey], used: list[str]) -> list[tuple[str, list[str]]]:
    out = []
    for other in surveys[1:]:
        have = {t.topic for t in other.topics if t.count}
        lacking = [t for t in used if t not in have]
        if lacking:
            out.append((other.path.name, lacking))
    return out
