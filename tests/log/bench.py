"""make log-bench: bi3d-log's frames/s on a long log, and its own cost beside the server's.

    python tests/log/bench.py --tool target/release/bi3d-log --url http://127.0.0.1:18083 \
        --server-pid PID --pair runs/bench/kitti/synth_1000000000 --frames 100 --out runs/log-bench

Writes (once) a log of FRAMES raw rgb8 pairs of the pair's pictures with their CameraInfo at 10 Hz
(mcap-ros2-support), then runs the tool over it per configuration (binary, quantized 8, adaptive)
and prints a table: wall time and frames/s end to end; the tool's CPU seconds (its own process:
reading, CDR, pairing, gRPC, writing the zstd MCAP) against the server's CPU seconds over the same
run, from /proc; and the server's mean per-frame time from the diagnostics it answered.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import time
from pathlib import Path

import numpy as np
from PIL import Image

CONFIGS = [
    ("binary", ["--params", "mode=binary&disparity=24"]),
    ("quantized 8", ["--params", "mode=quantized&levels=8"]),
    ("adaptive", ["--adaptive", "near_min=24&near_max=48&fence=9"]),
]


def write_log(path: Path, pair: Path, frames: int) -> None:
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    left = np.asarray(Image.open(pair / "left.png").convert("RGB"))
    right = np.asarray(Image.open(pair / "right.png").convert("RGB"))
    h, w = left.shape[:2]
    f, b, cx, cy = 721.5, 0.54, (w - 1) / 2, (h - 1) / 2
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as out:
        wr = Writer(out)
        s_img = wr.register_msgdef("sensor_msgs/msg/Image", ts.generate_msgdef("sensor_msgs/msg/Image", ros_version=2)[0])
        s_info = wr.register_msgdef("sensor_msgs/msg/CameraInfo", ts.generate_msgdef("sensor_msgs/msg/CameraInfo", ros_version=2)[0])
        for i in range(frames):
            t = 1_700_000_000_000_000_000 + i * 100_000_000
            stamp = {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000}
            for side, px, tx in (("left", left, 0.0), ("right", right, -f * b)):
                header = {"stamp": stamp, "frame_id": f"{side}_optical"}
                wr.write_message(f"/kitti/{side}/camera_info", s_info, {
                    "header": header, "height": h, "width": w, "distortion_model": "plumb_bob", "d": [0.0] * 5,
                    "k": [f, 0, cx, 0, f, cy, 0, 0, 1], "r": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                    "p": [f, 0, cx, tx, 0, f, cy, 0, 0, 0, 1, 0], "binning_x": 0, "binning_y": 0,
                    "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}, t, t)
                wr.write_message(f"/kitti/{side}/image_rect", s_img, {
                    "header": header, "height": h, "width": w, "encoding": "rgb8", "is_bigendian": 0,
                    "step": w * 3, "data": px.tobytes()}, t, t)
        wr.finish()
    tmp.rename(path)


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def server_ms(log: Path) -> list[float]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = []
    with open(log, "rb") as f:
        for _, _, _, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/bi3d/diagnostics"]):
            values = {kv.key: kv.value for kv in m.status[0].values}
            if "server_total_ms" in values:
                out.append(float(values["server_total_ms"]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tool", required=True)
    ap.add_argument("--url", required=True)
    ap.add_argument("--server-pid", type=int, required=True)
    ap.add_argument("--pair", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--inflight", default="2")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    log = a.out / f"kitti-{a.frames}.mcap"
    if not log.exists():
        write_log(log, a.pair, a.frames)
    print(f"log: {log} ({log.stat().st_size / 1e6:.0f} MB, {a.frames} pairs of {a.pair})")
    rows = []
    for name, args in CONFIGS:
        out = a.out / f"{name.replace(' ', '')}.mcap"
        before_tool = resource.getrusage(resource.RUSAGE_CHILDREN)
        before_server = cpu_s(a.server_pid)
        t0 = time.monotonic()
        subprocess.run([a.tool, "--input", str(log), "--output", str(out), "--url", a.url, "--inflight", a.inflight,
                        "--progress-every-s", "30", *args], check=True)
        wall = time.monotonic() - t0
        after_tool = resource.getrusage(resource.RUSAGE_CHILDREN)
        tool_cpu = (after_tool.ru_utime - before_tool.ru_utime) + (after_tool.ru_stime - before_tool.ru_stime)
        server_cpu = cpu_s(a.server_pid) - before_server
        ms = server_ms(out)
        rows.append({"mode": name, "frames": len(ms), "wall_s": wall, "frames_per_s": len(ms) / wall, "tool_cpu_s": tool_cpu,
                     "server_cpu_s": server_cpu, "tool_share": tool_cpu / server_cpu, "server_ms_mean": float(np.mean(ms)),
                     "output_mb": out.stat().st_size / 1e6})
    print("| mode | frames | wall s | frames/s | tool CPU s | server CPU s | tool / server CPU | server ms/frame (mean) | output MB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['mode']} | {r['frames']} | {r['wall_s']:.1f} | {r['frames_per_s']:.2f} | {r['tool_cpu_s']:.2f} | {r['server_cpu_s']:.1f} | "
              f"{100 * r['tool_share']:.1f} % | {r['server_ms_mean']:.0f} | {r['output_mb']:.0f} |")
    (a.out / "results.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
