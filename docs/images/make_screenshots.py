"""Make the README screenshots of `annotate view`: the native Rerun viewer under Xvfb, software-rendered.

    apt-get install -y xvfb xauth xdotool mesa-vulkan-drivers     # once (lavapipe: the GL backend lacks R32Float)
    MUJOCO_GL=egl .venv/bin/python docs/images/make_screenshots.py --work W [--episode E]

Writes docs/images/view_overview.png (the default blueprint, first frame) and
docs/images/view_scene.png (the 3D view and the head camera, playing from the middle of the episode).
The viewer's gRPC server binds 127.0.0.1 only. Each screenshot takes ~1 min of CPU.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent.parent
OUT = Path(__file__).resolve().parent


def screenshot(rrd: Path, png: Path, size: str = "1600x1000") -> None:
    rerun = ROOT / ".venv" / "bin" / "rerun"
    # the pointer parked on the empty top bar, so no hover tooltip lands in the picture
    # (egui only learns the pointer from motion events once its window exists: keep nudging it)
    nudge = "(while kill -0 $$ 2>/dev/null; do sleep 2; xdotool mousemove 1100 12 mousemove 1101 12; done) &"
    viewer = f"{nudge} exec {rerun} {rrd} --bind 127.0.0.1 --window-size {size} --screenshot-to {png}"
    cmd = ["xvfb-run", "-a", "-s", f"-screen 0 {size}x24", "sh", "-c", viewer]
    env = {**os.environ, "XDG_RUNTIME_DIR": tempfile.mkdtemp(prefix="xdg_")}
    subprocess.run(
        cmd, check=True, timeout=600, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )


def shrink(png: Path, width: int = 1600) -> None:
    import cv2

    img = cv2.imread(str(png))
    if img is not None and img.shape[1] > width:
        h = round(img.shape[0] * width / img.shape[1])
        cv2.imwrite(
            str(png),
            cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA),
            [cv2.IMWRITE_PNG_COMPRESSION, 9],
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--episode", default=None)
    args = ap.parse_args()

    import numpy as np
    import rerun.blueprint as rrb

    from annotator.view import ViewOptions, load_episode, open_recording
    from annotator.view.layout import scene_eye
    from annotator.view.record import record_episode
    from annotator.view.timelines import FRAME_TIMELINE

    tmp = Path(tempfile.mkdtemp(prefix="view_shots_"))
    opts = ViewOptions(work=args.work, episode=args.episode, save=tmp / "overview.rrd")
    ep = load_episode(opts)

    rec = open_recording(ep, opts, save_to=tmp / "overview.rrd")
    record_episode(rec, ep)
    rec.flush()
    rec.disconnect()
    screenshot(tmp / "overview.rrd", OUT / "view_overview.png")
    shrink(OUT / "view_overview.png")

    mid = int(ep.frame_index[ep.num_frames // 2])
    eye = scene_eye(ep)
    if eye is not None:  # closer and more from above than the overview's eye
        target = np.asarray(eye[1])
        eye = ((target + (np.asarray(eye[0]) - target) * np.array([0.75, 0.55, 1.1])).tolist(), eye[1])
    scene = rrb.Spatial3DView(
        origin="world",
        contents=[
            "$origin/**",
            "- $origin/*/collision_geometries/**",
            "- $origin/truth/**",
            *[f"- $origin/cameras/{c.name}/image/depth" for c in ep.cameras],
            *[f"- $origin/cameras/{c.name}/image/rgb" for c in ep.cameras if c.name != ep.graph_camera],
        ],
        name="3D: robot, Pose-Object Graph (orange robot nodes, green objects), CoT future (magenta)",
        eye_controls=rrb.EyeControls3D(position=eye[0], look_target=eye[1], eye_up=[0, 0, 1])
        if eye
        else None,
    )
    head = rrb.Spatial2DView(
        origin=f"world/cameras/{ep.graph_camera}/image",
        contents=["$origin/**", "- $origin/depth"],
        name=f"{ep.graph_camera}: detections",
    )
    bp = rrb.Blueprint(
        rrb.Horizontal(scene, head, column_shares=[3, 2]),
        rrb.TimePanel(timeline=FRAME_TIMELINE, state="collapsed"),
        rrb.BlueprintPanel(state="hidden"),
        rrb.SelectionPanel(state="hidden"),
    )
    import rerun as rr

    rec2 = rr.RecordingStream("graphcot-annotator", recording_id=f"{ep.episode}-scene")
    rec2.set_log_time_enabled(False)
    rec2.save(tmp / "scene.rrd", default_blueprint=bp)
    # only the second half of the episode, so the viewer opens in the middle of the task
    from dataclasses import replace

    from annotator.view.model import CameraView, CotView, GraphView

    half = ep.num_frames // 2
    keep = slice(half, None)

    def cam(c: CameraView) -> CameraView:
        sel = c.image_frames >= half
        return replace(
            c,
            image_frames=c.image_frames[sel] - half,
            images=tuple(b for b, s in zip(c.images, sel, strict=True) if s),
            media_types=tuple(m for m, s in zip(c.media_types, sel, strict=True) if s),
            T_base_cam=None if c.T_base_cam is None else c.T_base_cam[keep],
            depth_frames=None if c.depth_frames is None else c.depth_frames[c.depth_frames >= half] - half,
            depth=tuple(d for f, d in zip(c.depth_frames, c.depth, strict=True) if f >= half)
            if c.depth_frames is not None
            else (),
        )

    g = ep.graph
    c = ep.cot
    ep2 = replace(
        ep,
        frame_index=ep.frame_index[keep],
        stamp_ns=ep.stamp_ns[keep],
        state=None if ep.state is None else ep.state[keep],
        command=None,
        frame_valid=None,
        alignment=(),
        joint_streams=(),
        cameras=tuple(cam(x) for x in ep.cameras),
        truth=None,
        graph=None
        if g is None
        else GraphView(
            frames=g.frames[g.frames >= half] - half,
            graphs=tuple(x for f, x in zip(g.frames, g.graphs, strict=True) if f >= half),
        ),
        cot=None
        if c is None
        else CotView(
            frames=c.frames[c.frames >= half] - half,
            texts=tuple(t for f, t in zip(c.frames, c.texts, strict=True) if f >= half),
            records=tuple(r for f, r in zip(c.frames, c.records, strict=True) if f >= half),
        ),
    )
    record_episode(rec2, ep2)
    rec2.flush()
    rec2.disconnect()
    screenshot(tmp / "scene.rrd", OUT / "view_scene.png")
    shrink(OUT / "view_scene.png")
    print(f"wrote {OUT / 'view_overview.png'} and {OUT / 'view_scene.png'} (middle frame {mid})")


if __name__ == "__main__":
    main()
