"""URDF -> pytorch-kinematics chains, batched forward kinematics, camera poses.

One ``RobotModel`` per pipeline: the whole URDF tree as one pytorch-kinematics ``Chain`` in float64,
evaluated for every frame of an episode in one call. Joint vectors arrive in the ``[robot] joints``
order and are mapped onto the chain's parameters *by name*; mimic joints (which pytorch-kinematics
treats as independent) are filled from the joint they mimic with the URDF's multiplier and offset.

pytorch-kinematics builds its static joint offsets through float32 tensors (~4e-8 m error); the model
rebuilds them, and the joint axes, from the URDF's numbers in float64.

Camera poses: a camera's optical frame is looked up in ``/tf_static`` and its parents followed up to a
URDF link (``tf_static`` wins over the URDF for the fixed mounts, so a calibration lives there); if that
link moves, the mount is composed with FK: ``T_base_cam = T_base_link(q) @ T_link_cam``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from annotator.errors import GeometryError, RobotModelError
from annotator.geometry import invert_transform, make_transform, quat_xyzw_to_matrix, rpy_to_matrix

# --------------------------------------------------------------------------------- the robot model


# RobotModel.from_config's per-process cache (the latest model built).
_MODELS: dict[tuple[Any, ...], RobotModel] = {}


@dataclass(frozen=True)
class Mimic:
    joint: str
    multiplier: float
    offset: float


@dataclass(frozen=True)
class GraphLayout:
    """The robot part of the Pose-Object Graph: node order, labels, types and the chain edges."""

    # For each node: the URDF link whose origin is the node (a joint's child link, or the end effector).
    links: tuple[str, ...]
    # The node label: the joint's name for joint nodes, the link name for end effectors.
    labels: tuple[str, ...]
    # "joint" or "end_effector".
    types: tuple[str, ...]
    # Index (into the nodes) of each end effector, in `[robot] end_effectors` order.
    end_effector_nodes: tuple[int, ...]
    # Edges along each kinematic chain, (parent, child) node indices.
    edges: tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class Gripper:
    """An end effector's fingers: driven joints (in ``[robot] joints``) with URDF limits, and finger links."""

    end_effector: str
    joints: tuple[str, ...]
    limits: tuple[tuple[float, float], ...]  # (lower, upper); upper = open for prismatic fingers
    finger_links: tuple[str, ...]
    # The driven joint's value fully open and fully closed ([robot] grippers, else the URDF limits:
    # upper = open, lower = closed); NaN without a driven joint.
    open: float = float("nan")
    closed: float = float("nan")

    def closure(self, q: np.ndarray) -> np.ndarray:
        """How far the gripper has closed, 0 = open .. 1 = closed, from its joint's values (NaN unknown)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return (np.asarray(q, dtype=np.float64) - self.open) / (self.closed - self.open)


class RobotModel:
    """A URDF as one batched float64 pytorch-kinematics chain, with joint vectors mapped by name."""

    def __init__(
        self,
        urdf: Path,
        base_frame: str,
        joints: Sequence[str],
        end_effectors: Sequence[str] = (),
        graph_joints: Sequence[str] = (),
        grippers: Sequence[Any] = (),
    ) -> None:
        import torch

        self.urdf = Path(urdf)
        self.base_frame = base_frame
        self.joints = tuple(joints)
        self.end_effectors = tuple(end_effectors)
        if not self.urdf.is_file():
            raise RobotModelError(f"{self.urdf}: URDF not found; fix [robot] urdf")
        text = self.urdf.read_text(encoding="utf-8")
        self._chain, self._robot = _build_chain(text, self.urdf)
        self.robot_name = str(getattr(self._robot, "name", "") or "")
        self._param_names: list[str] = list(self._chain.get_joint_parameter_names())
        self._frame_names = set(self._chain.frame_to_idx)
        self._urdf_joints = {j.name: j for j in self._robot.joints}
        self._child_joint = {j.child: j for j in self._robot.joints}
        self.mimics: dict[str, Mimic] = {
            j.name: Mimic(j.mimic.joint, float(j.mimic.multiplier if j.mimic.multiplier is not None else 1.0),
                          float(j.mimic.offset if j.mimic.offset is not None else 0.0))
            for j in self._robot.joints
            if getattr(j, "mimic", None) is not None
        }
        for name in self.joints:
            if name not in self._urdf_joints:
                raise RobotModelError(f"{self.urdf}: [robot] joints names joint '{name}', which the URDF lacks")
            if self._urdf_joints[name].type == "fixed":
                raise RobotModelError(f"{self.urdf}: [robot] joints names '{name}', a fixed joint; remove it")
        self.require_links([base_frame], "[robot] base_frame")
        self.require_links(self.end_effectors, "[robot] end_effectors")
        # Map the state vector onto the chain parameters: (param index, state column, multiplier, offset).
        col = {n: i for i, n in enumerate(self.joints)}
        self._unset: set[str] = set()
        src, mult, off = [], [], []
        for p in self._param_names:
            c, m, o = self._resolve(p, col, 0)
            src.append(c)
            mult.append(m)
            off.append(o)
            if c < 0:
                self._unset.add(p)
        self._src = np.array(src, dtype=np.int64)
        self._mult = np.array(mult, dtype=np.float64)
        self._off = np.array(off, dtype=np.float64)
        self._torch = torch
        self._graph_joints = tuple(graph_joints)
        # [robot] grippers (config.GripperConfig), one per end effector, or () to infer them.
        self._grippers = dict(zip(self.end_effectors, grippers, strict=False)) if grippers else {}
        for g in self._grippers.values():
            self.require_links(g.finger_links, "[robot] grippers finger_links")

    @classmethod
    def from_config(cls, robot: Any) -> RobotModel:
        """From a ``RobotConfig`` (``[robot]``): one model per process for a URDF (path, size, mtime) and
        the section's names, so a worker builds the chain once, not once per episode (the model is never
        changed after it is built)."""
        grippers = getattr(robot, "grippers", ())

        def build() -> RobotModel:
            return cls(robot.urdf, robot.base_frame, robot.joints, robot.end_effectors, robot.graph_joints, grippers)

        try:
            st = Path(robot.urdf).stat()
        except OSError:  # the constructor says what is wrong
            return build()
        key = (str(Path(robot.urdf).resolve()), st.st_size, st.st_mtime_ns, robot.base_frame, tuple(robot.joints),
               tuple(robot.end_effectors), tuple(robot.graph_joints), repr(grippers))
        model = _MODELS.get(key)
        if model is None:
            model = build()
            _MODELS.clear()  # one robot at a time: a worker serves one pipeline
            _MODELS[key] = model
        return model

    # ----------------------------------------------------------------------------- structure
    def _resolve(self, param: str, col: dict[str, int], depth: int) -> tuple[int, float, float]:
        if param in col:
            return col[param], 1.0, 0.0
        mimic = self.mimics.get(param)
        if mimic is not None and depth < 16:
            c, m, o = self._resolve(mimic.joint, col, depth + 1)
            return c, mimic.multiplier * m, mimic.multiplier * o + mimic.offset
        return -1, 0.0, 0.0

    def has_link(self, name: str) -> bool:
        return name in self._frame_names

    def require_links(self, links: Sequence[str], what: str) -> None:
        for link in links:
            if link not in self._frame_names:
                raise RobotModelError(
                    f"{self.urdf}: {what} names link '{link}', which the URDF lacks; use one of its links "
                    f"(e.g. {', '.join(sorted(self._frame_names)[:6])}, ...)"
                )

    def path_joints(self, link: str) -> list[str]:
        """The URDF joints from the root down to ``link`` (fixed ones included), root first."""
        self.require_links([link], "a link")
        out = []
        cur = link
        while cur in self._child_joint:
            j = self._child_joint[cur]
            out.append(j.name)
            cur = j.parent
        return out[::-1]

    def moving_joints(self, link: str) -> list[str]:
        """The movable joints that move ``link`` relative to the base frame."""
        mine, base = self.path_joints(link), self.path_joints(self.base_frame)
        differ = set(mine) ^ set(base)
        return [j for j in [*mine, *base] if j in differ and self._urdf_joints[j].type != "fixed"]

    def is_static(self, link: str) -> bool:
        return not self.moving_joints(link)

    def _check_determined(self, links: Sequence[str]) -> None:
        for link in links:
            for j in self.moving_joints(link):
                if j in self._unset:
                    raise RobotModelError(
                        f"{self.urdf}: link '{link}' moves with joint '{j}', which is not in [robot] joints "
                        f"(nor a mimic of one); add it to [robot] joints"
                    )

    def graph_layout(self) -> GraphLayout:
        """Node order: per arm (``end_effectors`` order) its joint origins, root first, then its EE."""
        wanted = set(self._graph_joints or self.joints)
        for j in self._graph_joints:
            if j not in self._urdf_joints:
                raise RobotModelError(f"{self.urdf}: [robot] graph_joints names joint '{j}', which the URDF lacks")
        links: list[str] = []
        labels: list[str] = []
        types: list[str] = []
        ee_nodes: list[int] = []
        edges: list[tuple[int, int]] = []
        for ee in self.end_effectors:
            arm = [j for j in self.path_joints(ee) if j in wanted and j in self.moving_joints(ee)]
            first = len(links)
            for j in arm:
                links.append(self._urdf_joints[j].child)
                labels.append(j)
                types.append("joint")
            links.append(ee)
            labels.append(ee)
            types.append("end_effector")
            ee_nodes.append(len(links) - 1)
            edges += [(i, i + 1) for i in range(first, len(links) - 1)]
        return GraphLayout(tuple(links), tuple(labels), tuple(types), tuple(ee_nodes), tuple(edges))

    def gripper(self, ee: str) -> Gripper:
        """The gripper of an end effector: the ``[robot] joints`` (and their mimics) that hang from the
        links between the arm's last moving joint and ``ee`` without moving ``ee`` (the fingers)."""
        path = self.path_joints(ee)
        moving = [i for i, j in enumerate(path) if self._urdf_joints[j].type != "fixed"]
        hand_links = {self._urdf_joints[j].child for j in path[(moving[-1] if moving else 0):]}
        on_path = set(path)
        fingers = [j.name for j in self._robot.joints
                   if j.parent in hand_links and j.name not in on_path and j.type in ("prismatic", "revolute")
                   and (j.name in self.joints or (j.name in self.mimics and self._resolve(j.name, {n: 0 for n in self.joints}, 0)[0] >= 0))]
        driven = [j for j in fingers if j in self.joints]
        limits = []
        for j in driven:
            lim = getattr(self._urdf_joints[j], "limit", None)
            lo = float(lim.lower) if lim is not None and lim.lower is not None else 0.0
            hi = float(lim.upper) if lim is not None and lim.upper is not None else 0.0
            limits.append((lo, hi))
        finger_links = tuple(self._urdf_joints[j].child for j in fingers)
        conf = self._grippers.get(ee)
        if conf is not None:  # [robot] grippers: the joint, its direction and the finger pads as configured
            return Gripper(ee, (conf.joint,), (limits[driven.index(conf.joint)] if conf.joint in driven else
                                               (min(conf.open, conf.closed), max(conf.open, conf.closed)),),
                           tuple(conf.finger_links) or finger_links, float(conf.open), float(conf.closed))
        if driven:
            return Gripper(ee, tuple(driven), tuple(limits), finger_links, limits[0][1], limits[0][0])
        return Gripper(ee, tuple(driven), tuple(limits), finger_links)

    # ----------------------------------------------------------------------------- kinematics
    def chain_inputs(self, q: np.ndarray) -> np.ndarray:
        """State vectors (F, J) in ``[robot] joints`` order -> chain parameter vectors (F, P)."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        if q.shape[-1] != len(self.joints):
            raise RobotModelError(
                f"{self.urdf}: joint vectors have {q.shape[-1]} values, [robot] joints lists {len(self.joints)}"
            )
        th = np.zeros((q.shape[0], len(self._param_names)))
        has = self._src >= 0
        th[:, has] = q[:, self._src[has]] * self._mult[has] + self._off[has]
        return th

    def link_poses(self, q: np.ndarray, links: Sequence[str]) -> np.ndarray:
        """``T_base_link`` (F, L, 4, 4) float64 for state vectors ``q`` (F, J) or (J,), in one batched call."""
        links = list(links)
        self.require_links(links, "a requested link")
        self._check_determined(links)
        torch = self._torch
        th = torch.from_numpy(self.chain_inputs(q))
        names = [*links, self.base_frame]
        idx = self._chain.get_frame_indices(*names)
        # One thread: a batch of an episode's frames gains nothing from more, and on a busy machine torch's
        # worker threads spin-wait (measured: 50x the wall time on 2 shared cores); also run-to-run identical.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with torch.no_grad():
                all_T = self._chain.forward_kinematics_tensor(th)
        finally:
            torch.set_num_threads(threads)
        T = all_T[idx].permute(1, 0, 2, 3).numpy()  # (F, L+1, 4, 4), root frame
        T_base_root = invert_transform(T[:, -1])
        return np.einsum("fij,fljk->flik", T_base_root, T[:, :-1])

    def positions(self, q: np.ndarray, links: Sequence[str]) -> np.ndarray:
        """Link origins in the base frame, (F, L, 3)."""
        return self.link_poses(q, links)[..., :3, 3]


def check_robot_names(robot: Any, source: Path) -> None:
    """When a pipeline is loaded: the URDF parses and holds every name ``[robot]`` uses, the joints
    (movable), graph joints, base frame and end effectors. (Camera frames may hang from a URDF link
    through the log's /tf_static: ``check_camera_frame`` at ingest.)"""
    from annotator.urdf import urdf_names

    urdf = Path(robot.urdf)
    links, joints = urdf_names(urdf, f"{source}: [robot] urdf")

    def some(names: Sequence[str] | set[str]) -> str:
        return ", ".join(sorted(names)[:6]) + (", ..." if len(names) > 6 else "")

    for key, names in (("joints", robot.joints), ("graph_joints", robot.graph_joints)):
        for name in names:
            if name not in joints:
                raise RobotModelError(
                    f"{source}: [robot] {key}: joint '{name}' is not in {urdf} (its joints: {some(set(joints))})"
                )
            if key == "joints" and joints[name] == "fixed":
                raise RobotModelError(f"{source}: [robot] joints: '{name}' is a fixed joint of {urdf}; remove it")
    for key, names in (("base_frame", (robot.base_frame,)), ("end_effectors", robot.end_effectors)):
        for name in names:
            if name not in links:
                raise RobotModelError(
                    f"{source}: [robot] {key}: link '{name}' is not in {urdf} (its links: {some(links)})"
                )


def check_camera_frame(urdf: Path, base_frame: str, tf_static: Sequence[dict[str, Any]], frame: str, key: str,
                       log: Path) -> None:
    """What ``resolve_mount`` will need, checked at ingest with the URDF read as XML only: ``frame``
    walked up /tf_static (``walk_tf_static``) ends at a URDF link; else a GeometryError."""
    from annotator.urdf import urdf_names

    links, _ = urdf_names(urdf)
    cur, _T, path = walk_tf_static(tf_static, frame, base_frame, str(log))
    if cur not in links:
        how = "is neither in /tf_static nor" if len(path) == 1 else f"hangs in /tf_static from '{cur}', which is not"
        raise GeometryError(
            f"{log}: {key} '{frame}' {how} a link of {urdf}; fix {key} or publish the camera's mount on /tf_static"
        )


def _build_chain(text: str, urdf: Path) -> tuple[Any, Any]:
    import pytorch_kinematics as pk
    import torch
    from pytorch_kinematics.urdf_parser_py.urdf import URDF
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core as xml_core

    from annotator.urdf import kinematic_xml

    text = kinematic_xml(text, urdf)  # what ROS reads: links, joints, materials (checked)
    previous = xml_core.on_error
    xml_core.on_error = lambda message: None  # "Unknown tag" chatter about vendor tags inside links
    try:
        robot = URDF.from_xml_string(text)
        chain = pk.build_chain_from_urdf(text).to(dtype=torch.float64)
    except Exception as err:  # the parser raises anything from ParseError to KeyError
        reason = " ".join(str(err).split())[:240]
        raise RobotModelError(f"{urdf}: URDF cannot be parsed ({type(err).__name__}: {reason}); fix the file") from err
    finally:
        xml_core.on_error = previous
    # Rebuild the static offsets and axes in float64 from the URDF's numbers.
    child_joint = {j.child: j for j in robot.joints}
    links = robot.link_map
    offsets = []
    axes = torch.zeros_like(chain.axes)
    for i in range(chain._num_frames):
        name = chain.idx_to_frame[i]
        link = links.get(name)
        T = np.eye(4)
        if link is not None and getattr(link, "origin", None) is not None:
            T = _origin_matrix(link.origin)
        joint = child_joint.get(name)
        if joint is not None:
            T = T @ _origin_matrix(joint.origin)
        offsets.append(T)
        if joint is not None and joint.type != "fixed":
            ax = np.asarray(joint.axis if joint.axis is not None else (1.0, 0.0, 0.0), dtype=np.float64)
            jnt_idx = int(chain.joint_indices[i])
            axes[jnt_idx] = torch.from_numpy(ax / np.linalg.norm(ax))
    new = torch.from_numpy(np.stack(offsets))
    # Only where the layout is the one we expect (a guard against pytorch-kinematics internals changing).
    if new.shape == chain._static_offsets.shape and torch.allclose(new, chain._static_offsets, atol=1e-5):
        chain._static_offsets = new
        chain.axes = axes
        chain.float64_offsets = True
    return chain, robot


def _origin_matrix(origin: Any) -> np.ndarray:
    if origin is None:
        return np.eye(4)
    xyz = origin.xyz if origin.xyz is not None else (0.0, 0.0, 0.0)
    rpy = origin.rpy if origin.rpy is not None else (0.0, 0.0, 0.0)
    return make_transform(rpy_to_matrix(rpy), xyz)


# --------------------------------------------------------------------------------- camera poses


@dataclass(frozen=True)
class CameraMount:
    """Where a camera frame hangs: a URDF link and the fixed ``T_link_frame`` from /tf_static."""

    frame: str
    link: str
    T_link_frame: np.ndarray
    # The tf_static frames walked, camera first.
    path: tuple[str, ...]


def tf_static_lookup(tf_static: Sequence[dict[str, Any]]) -> dict[str, tuple[str, np.ndarray]]:
    """``{child: (parent, T_parent_child)}`` from ingest/tf_static.json records."""
    out: dict[str, tuple[str, np.ndarray]] = {}
    for rec in tf_static:
        T = make_transform(quat_xyzw_to_matrix(rec["rotation_xyzw"]), rec["translation"])
        out[str(rec["child"]).lstrip("/")] = (str(rec["parent"]).lstrip("/"), T)
    return out


def walk_tf_static(
    tf_static: Sequence[dict[str, Any]], frame: str, stop: str, where: str = "tf_static"
) -> tuple[str, np.ndarray, tuple[str, ...]]:
    """Follow /tf_static parents from ``frame`` until ``stop`` or a frame without a parent.

    Returns the frame reached, ``T_<reached>_<frame>`` and the frames walked (``frame`` first). A loop
    is a GeometryError naming ``where``: the one tf walk of the package (``resolve_mount``, the shards'
    info.json extrinsics).
    """
    lookup = tf_static_lookup(tf_static)
    T = np.eye(4)
    cur = frame.lstrip("/")
    path = [cur]
    while cur in lookup and cur != stop:
        parent, T_parent_cur = lookup[cur]
        T = T_parent_cur @ T
        cur = parent
        if cur in path:
            raise GeometryError(f"{where}: frame '{frame}': /tf_static has a loop through '{cur}'")
        path.append(cur)
    return cur, T, tuple(path)


def resolve_mount(model: RobotModel, tf_static: Sequence[dict[str, Any]], frame: str, where: str = "tf_static") -> CameraMount:
    """Walk /tf_static parents from ``frame`` up to a URDF link (the base frame ends the walk)."""
    cur, T, path = walk_tf_static(tf_static, frame, model.base_frame, where)
    if not model.has_link(cur):
        if len(path) == 1:
            raise GeometryError(
                f"{where}: camera frame '{frame}' is neither in /tf_static nor a link of {model.urdf}; "
                f"publish its mount on /tf_static or fix [cameras.*] frame"
            )
        raise GeometryError(
            f"{where}: camera frame '{frame}' hangs from '{cur}' in /tf_static, which is not a link of "
            f"{model.urdf}; fix the URDF or the mount"
        )
    return CameraMount(frame, cur, T, path)


def camera_poses(model: RobotModel, mount: CameraMount, q: np.ndarray) -> np.ndarray:
    """``T_base_cam`` (F, 4, 4) for state vectors (F, J): FK of the mount link composed with the mount."""
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    T_base_link = model.link_poses(q, [mount.link])[:, 0]
    return T_base_link @ mount.T_link_frame
