"""The explicit Rerun blueprint of ``annotate view``: 3D scene, cameras, time series, text."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from annotator.view.model import EpisodeView

if TYPE_CHECKING:
    import rerun.blueprint as rrb


def scene_eye(ep: EpisodeView) -> tuple[list[float], list[float]] | None:
    """A 3D eye (position, look target) that frames the graph's nodes over the episode from the
    front-left, above; None without a graph (the viewer's default)."""
    if ep.graph is None or not ep.graph.graphs:
        return None
    pts = np.concatenate([g.positions.reshape(-1, 3) for g in ep.graph.graphs])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] == 0:
        return None
    lo, hi = np.percentile(pts, 2, axis=0), np.percentile(pts, 98, axis=0)
    target = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 0.3)
    position = target + radius * np.array([1.6, 1.2, 1.4])
    return position.round(3).tolist(), target.round(3).tolist()


def blueprint(ep: EpisodeView) -> rrb.Blueprint:
    """3D view (robot, graph, cameras, imagined future) and the cameras on the left; the joint and
    alignment plots and the CoT / alignment-report documents on the right."""
    import rerun.blueprint as rrb

    from annotator.view.timelines import CLOCK_TIMELINE

    cams = [c.name for c in ep.cameras]
    graph_cam = ep.graph_camera if ep.graph_camera in cams else (cams[0] if cams else "")
    cam_views: list[rrb.View] = []
    for c in cams:
        origin = f"world/cameras/{c}/image"
        cam_views.append(rrb.Spatial2DView(origin=origin, contents=["$origin/**", "- $origin/depth"], name=c))
    if graph_cam and ep.camera(graph_cam) is not None and ep.camera(graph_cam).depth_frames is not None:  # type: ignore[union-attr]
        origin = f"world/cameras/{graph_cam}/image"
        cam_views.append(
            rrb.Spatial2DView(origin=origin, contents=["$origin", "$origin/depth"], name=f"{graph_cam} depth")
        )
    eye = scene_eye(ep)
    scene = rrb.Spatial3DView(
        origin="world",
        contents=["$origin/**", "- $origin/*/collision_geometries/**"],
        name=f"3D ({ep.base_frame}): robot, Pose-Object Graph, cameras, CoT future",
        eye_controls=rrb.EyeControls3D(position=eye[0], look_target=eye[1], eye_up=[0, 0, 1])
        if eye
        else None,
    )
    joints = rrb.Tabs(
        *[rrb.TimeSeriesView(origin=f"timeseries/joints/{j}", name=j) for j in ep.joint_names],
        name="joints: state / command / imagined",
    )
    align = rrb.TimeSeriesView(origin="timeseries/align", name="alignment |Δt| (ms), flagged frames")
    docs = rrb.Tabs(
        rrb.TextDocumentView(origin="text/cot", name="CoT"),
        rrb.TextDocumentView(origin="text/alignment_report", name="alignment report"),
    )
    left = rrb.Vertical(scene, rrb.Grid(*cam_views), row_shares=[3, 2]) if cam_views else rrb.Vertical(scene)
    right = rrb.Vertical(joints, align, docs, row_shares=[2, 1, 2])
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[3, 2]),
        rrb.TimePanel(timeline=CLOCK_TIMELINE, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )
