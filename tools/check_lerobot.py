"""Load our LeRobot exports with the real lerobot and check them against the shards they came from.

Runs in lerobot's own venv (tools/lerobot_venv.sh; `make check-lerobot` does everything), never imports
`annotator`. For each dataset folder:

- v3.0 is opened as it is; v2.1 (which lerobot 0.6.1 refuses) is first converted on a copy with
  lerobot's own `convert_dataset_v21_to_v30`, the path its users take.
- `LeRobotDataset(repo_id, root=D, delta_timestamps={"action": [k/fps for k in 1..H]})`, then every
  frame of every episode: its video frames decode (PSNR against the shard's JPEG >= --min-psnr),
  `observation.state` equals the shards' exactly, LeRobot's action chunk (t+1..t+H) equals the shards'
  `action` of row t exactly (rows whose window crosses a frame the shards left out are counted apart),
  the graph (positions per node slot, masks, edges), CoT text / record, feasibility, depth and true
  stamp come back. A DataLoader batch is collated. Exit 1 on any mismatch.

usage: python tools/check_lerobot.py --shards S D1 [D2 ...]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402


def shard_rows(shards: Path) -> list[dict]:
    info = json.loads((shards / "meta" / "info.json").read_text())
    rows: list[dict] = []
    for f in info["files"]:
        rows.extend(pq.read_table(shards / f).to_pylist())
    rows.sort(key=lambda r: r["index"])
    return rows


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def frame_keys(types: list[str], labels: list[str]) -> list[tuple[str, str, int]]:
    seen: dict[tuple[str, str], int] = {}
    out = []
    for t, lb in zip(types, labels, strict=True):
        k = seen.get((t, lb), 0)
        seen[(t, lb)] = k + 1
        out.append((t, lb, k))
    return out


def open_dataset(root: Path, work: Path) -> tuple[Path, str]:
    info = json.loads((root / "meta" / "info.json").read_text())
    version = info["codebase_version"]
    if version == "v3.0":
        return root, version
    copy = work / f"{root.name}_v21"
    shutil.copytree(root, copy)
    t0 = time.monotonic()
    cmd = [
        sys.executable,
        "-m",
        "lerobot.scripts.convert_dataset_v21_to_v30",
        "--repo-id=local/check",
        f"--root={copy}",
        "--push-to-hub=false",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode:
        print(res.stdout[-3000:], res.stderr[-3000:])
        raise SystemExit(f"FAIL {root}: lerobot's v2.1 -> v3.0 converter failed")
    print(
        f"  {root}: v2.1 converted by lerobot's convert_dataset_v21_to_v30 in {time.monotonic() - t0:.1f} s"
    )
    return copy, version


def check(root: Path, rows: list[dict], min_psnr: float, work: Path) -> bool:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    path, version = open_dataset(root, work)
    info = json.loads((root / "meta" / "info.json").read_text())  # lerobot's converter drops our 'graphcot'

    fps = info["fps"]
    g = info["graphcot"]
    horizon = int(g["action"]["horizon"])
    slots = {(s["type"], s["label"], s["repeat"]): i for i, s in enumerate(g["graph"]["slots"])}
    cams = g["cameras"]
    t0 = time.monotonic()
    ds = LeRobotDataset(
        "local/check", root=path, delta_timestamps={"action": [k / fps for k in range(1, horizon + 1)]}
    )
    print(
        f"  {root} ({version}): {ds.num_episodes} episodes, {len(ds)} frames, fps {ds.fps}, "
        f"camera keys {ds.meta.camera_keys}"
    )
    if len(ds) != len(rows):
        print(f"FAIL: {len(ds)} frames, the shards have {len(rows)}")
        return False
    bad: list[str] = []
    worst = float("inf")
    chunk_exact = chunk_skipped = 0
    by_ep: dict[int, list[int]] = {}
    for r in rows:
        by_ep.setdefault(r["episode_index"], []).append(r["frame_index"])
    for i in range(len(ds)):
        item, row = ds[i], rows[i]
        where = (
            f"frame {i} (episode {item['episode_index'].item()}, frame_index {item['frame_index'].item()})"
        )
        if not torch.equal(
            item["observation.state"], torch.tensor(row["observation.state"], dtype=torch.float32)
        ):
            bad.append(f"{where}: observation.state differs")
        abs_t = abs(float(item["timestamp"]) - item["frame_index"].item() / fps)
        if abs_t > 1e-4 or item["index"].item() != i:
            bad.append(f"{where}: timestamp/index off")
        if (
            item["stamp_ns"].item() != row["stamp_ns"]
            or item["source_frame_index"].item() != row["frame_index"]
        ):
            bad.append(f"{where}: stamp_ns / source_frame_index differ")
        # the action window t+1..t+H, unless a frame left out of the shards falls in it
        fr = by_ep[row["episode_index"]]
        k = item["frame_index"].item()
        window = fr[k : k + horizon + 1]
        if all(b - a == 1 for a, b in zip(window, window[1:], strict=False)):
            ours = torch.tensor(row["action"], dtype=torch.float32)
            if not torch.equal(item["action"], ours):
                bad.append(
                    f"{where}: action chunk differs (max {float((item['action'] - ours).abs().max()):.3g})"
                )
            chunk_exact += 1
        else:
            chunk_skipped += 1
        # graph
        pos, mask = item["graph.node_positions"], item["graph.node_mask"]
        where_slots = [slots[k] for k in frame_keys(row["graph.node_types"], row["graph.node_labels"])]
        if int(mask.sum()) != len(where_slots) or not all(bool(mask[s]) for s in where_slots):
            bad.append(f"{where}: graph.node_mask differs")
        elif not torch.equal(
            pos[where_slots], torch.tensor(row["graph.node_positions"], dtype=torch.float32)
        ):
            bad.append(f"{where}: graph.node_positions differ")
        elif [bool(item["graph.node_valid"][s]) for s in where_slots] != list(row["graph.node_valid"]):
            bad.append(f"{where}: graph.node_valid differs")
        edges = item["graph.edge_index"][item["graph.edge_mask"]].tolist()
        if edges != [[where_slots[a], where_slots[b]] for a, b in row["graph.edge_index"]]:
            bad.append(f"{where}: graph.edge_index differs")
        if item["cot.text"] != row["cot.text"] or item["cot.json"] != row["cot.json"]:
            bad.append(f"{where}: CoT differs")
        if item["cot.feasibility"] != json.loads(row["cot.json"]).get("feasibility", ""):
            bad.append(f"{where}: cot.feasibility differs")
        if len(json.loads(item["graph.detections"])) != len(row["detections"] or []):
            bad.append(f"{where}: graph.detections differ")
        for name, cam in cams.items():
            src = cam["source_camera"]
            img = item[f"observation.images.{name}"]
            jpeg = row[f"observation.images.{src}"]
            if jpeg is not None:
                ref = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
                got = (img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                p = psnr(got, ref)
                worst = min(worst, p)
                if p < min_psnr:
                    bad.append(f"{where}: camera {name} PSNR {p:.1f} dB < {min_psnr}")
            if cam.get("depth") and row[f"observation.depth.{src}"] is not None:
                ref_d = np.frombuffer(row[f"observation.depth.{src}"], "<u2").reshape(img.shape[1:])
                if not np.array_equal(item[f"depth.{name}"].numpy(), ref_d):
                    bad.append(f"{where}: depth.{name} differs")
        if len(bad) > 20:
            break
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4, shuffle=False)))
    print(
        f"    DataLoader batch: action {tuple(batch['action'].shape)}, graph.node_positions "
        f"{tuple(batch['graph.node_positions'].shape)}, cot.text: list of {len(batch['cot.text'])} str"
    )
    print(
        f"    every frame iterated in {time.monotonic() - t0:.1f} s; video PSNR min {worst:.2f} dB; "
        f"action chunks equal on {chunk_exact} frames ({chunk_skipped} windows cross a frame left out of the "
        f"shards, not compared)"
    )
    for b in bad[:20]:
        print("    FAIL", b)
    return not bad


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shards", type=Path, required=True)
    ap.add_argument("--min-psnr", type=float, default=35.0)
    ap.add_argument("datasets", type=Path, nargs="+")
    args = ap.parse_args()
    import lerobot

    print(
        f"lerobot {lerobot.__version__ if hasattr(lerobot, '__version__') else '?'} from {lerobot.__file__}"
    )
    rows = shard_rows(args.shards)
    ok = True
    with tempfile.TemporaryDirectory() as work:
        for d in args.datasets:
            ok = check(d, rows, args.min_psnr, Path(work)) and ok
    print("check-lerobot: OK" if ok else "check-lerobot: FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
