"""Input logs for the log tool's test, written with third-party writers from the dev pairs.

    python tests/log/make_logs.py OUT_DIR LEFT.png RIGHT.png

Writes, all at 10 Hz from stamp 1700000000 s, each frame of the same pair, with a stereo calibration
(left P: f, cx, cy; right P[3] = -f * B):

- ros2.mcap (mcap-ros2-support, zstd chunks): sensor_msgs/Image rgb8 on /stereo/{left,right}/image_rect
  and sensor_msgs/CameraInfo on /stereo/{left,right}/camera_info; FRAMES pairs, then a left picture
  without its right (unpaired), then a pair whose left declares one row more than its data (the
  service refuses it), then one more good pair.
- compressed.mcap (mcap-ros2-support, lz4 chunks): sensor_msgs/CompressedImage png of the pair's files.
- foxglove.mcap (mcap-protobuf-support): foxglove.CompressedImage png + foxglove.CameraCalibration.
- bag/ (rosbags, rosbag2 with MCAP storage, metadata.yaml): sensor_msgs/Image bgr8 + CameraInfo.
- raw.mcap (mcap-ros2-support): the pair as raw cameras would have taken it, made with a known
  calibration: each side's raw camera (K_raw, plumb_bob D, a small rotation R into the rectified
  frame) sampled from the rectified picture, with that CameraInfo (D, K, R and the rectified P).
  The raw pictures also as raw_{left,right}.png, and each raw camera's calibration as a ROS
  camera_info YAML (raw_{left,right}.yaml, camera_calibration_parsers' layout, written by
  ruamel.yaml), for the server's own rectification (rectify=true).
- calib.json: the calibration, and every frame's stamp and frame id as written.

Message definitions come from rosbags' ROS 2 Humble type store, not from the tool under test.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image

FRAMES = 3
F, B = 500.0, 0.12
T0 = 1_700_000_000
LEFT_ID, RIGHT_ID = "stereo_left_optical", "stereo_right_optical"


def stamp(i: int) -> tuple[int, int]:
    return T0 + i // 10, (i % 10) * 100_000_000


def ns(i: int) -> int:
    s, n = stamp(i)
    return s * 1_000_000_000 + n


def rot(ax: float, ay: float) -> np.ndarray:
    """A rotation by ax about x, then ay about y (rad)."""
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    return ry @ rx


def distorted(rect: np.ndarray, k: np.ndarray, d: np.ndarray, r: np.ndarray, f: float, cx: float, cy: float) -> np.ndarray:
    """What a raw camera (K, plumb_bob D, R: raw to rectified) sees of a rectified picture whose camera is
    the pinhole (f, cx, cy): each raw pixel undistorted (fixed-point iteration, as OpenCV's
    undistortPoints), rotated into the rectified frame, projected, and the picture sampled there."""
    h, w = rect.shape[:2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    xd, yd = (u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1]
    k1, k2, p1, p2, k3 = d
    x, y = xd.copy(), yd.copy()
    for _ in range(20):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        x = (xd - (2 * p1 * x * y + p2 * (r2 + 2 * x * x))) / radial
        y = (yd - (p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)) / radial
    ray = np.stack([x, y, np.ones_like(x)], -1) @ r.T
    su, sv = f * ray[..., 0] / ray[..., 2] + cx, f * ray[..., 1] / ray[..., 2] + cy
    x0, y0 = np.floor(su).astype(int), np.floor(sv).astype(int)
    fx, fy = (su - x0)[..., None], (sv - y0)[..., None]
    inside = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1)
    x0, y0 = np.clip(x0, 0, w - 2), np.clip(y0, 0, h - 2)
    img = rect.astype(np.float64)
    out = (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x0 + 1] * fx * (1 - fy)
           + img[y0 + 1, x0] * (1 - fx) * fy + img[y0 + 1, x0 + 1] * fx * fy)
    out[~inside] = 0
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def write_camera_info_yaml(path: Path, name: str, w: int, h: int, k, d, r, p) -> None:
    """One camera's calibration in the layout ROS's camera_calibration_parsers writes (and
    camera_info_manager reads): rows, cols and a flow list of data for every matrix."""
    from ruamel.yaml import YAML
    from ruamel.yaml.comments import CommentedSeq

    def matrix(rows: int, cols: int, values) -> dict:
        data = CommentedSeq(float(v) for v in np.asarray(values, dtype=float).ravel())
        data.fa.set_flow_style()
        return {"rows": rows, "cols": cols, "data": data}

    yaml = YAML()
    yaml.default_flow_style = False
    with open(path, "w") as f:
        yaml.dump({
            "image_width": w, "image_height": h, "camera_name": name,
            "camera_matrix": matrix(3, 3, k),
            "distortion_model": "plumb_bob",
            "distortion_coefficients": matrix(1, len(d), d),
            "rectification_matrix": matrix(3, 3, r),
            "projection_matrix": matrix(3, 4, p),
        }, f)


def main() -> None:
    out, left_png, right_png = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
    out.mkdir(parents=True, exist_ok=True)
    left = np.asarray(Image.open(left_png).convert("RGB"))
    right = np.asarray(Image.open(right_png).convert("RGB"))
    h, w = left.shape[:2]
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0

    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Img, Info, Roi = T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/CameraInfo"], T["sensor_msgs/msg/RegionOfInterest"]
    Comp = T["sensor_msgs/msg/CompressedImage"]

    def header(i: int, frame_id: str):
        s, n = stamp(i)
        return Header(stamp=Time(sec=s, nanosec=n), frame_id=frame_id)

    def info(i: int, frame_id: str, tx: float):
        return Info(
            header=header(i, frame_id), height=h, width=w, distortion_model="plumb_bob",
            d=np.zeros(5), k=np.array([F, 0, cx, 0, F, cy, 0, 0, 1.0]), r=np.eye(3).ravel(),
            p=np.array([F, 0, cx, tx, 0, F, cy, 0, 0, 0, 1.0, 0]), binning_x=0, binning_y=0,
            roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )

    def image(i: int, frame_id: str, px: np.ndarray, encoding: str, height: int | None = None):
        return Img(header=header(i, frame_id), height=height or px.shape[0], width=px.shape[1], encoding=encoding,
                   is_bigendian=0, step=px.shape[1] * 3, data=np.ascontiguousarray(px).ravel())

    frames: list[dict] = []
    # ros2.mcap: raw rgb8, an unpaired left, a refused pair, a last good pair
    from mcap_ros2.writer import Writer as Ros2Writer

    def msgdef(name: str) -> str:
        return ts.generate_msgdef(name, ros_version=2)[0]

    def as_dict(msg) -> dict:
        """rosbags' message objects as the plain dicts mcap-ros2-support serialises."""
        if hasattr(msg, "__dataclass_fields__"):
            return {k: as_dict(getattr(msg, k)) for k in msg.__dataclass_fields__ if k != "__msgtype__"}
        if isinstance(msg, np.ndarray):
            return bytes(msg) if msg.dtype == np.uint8 else msg.tolist()
        return msg

    with open(out / "ros2.mcap", "wb") as f:
        wr = Ros2Writer(f)
        s_img, s_info = wr.register_msgdef("sensor_msgs/msg/Image", msgdef("sensor_msgs/msg/Image")), wr.register_msgdef(
            "sensor_msgs/msg/CameraInfo", msgdef("sensor_msgs/msg/CameraInfo"))
        plan = ["pair"] * FRAMES + ["left_only", "refused", "pair"]
        for i, kind in enumerate(plan):
            t = ns(i)
            wr.write_message("/stereo/left/camera_info", s_info, as_dict(info(i, LEFT_ID, 0.0)), t, t)
            wr.write_message("/stereo/right/camera_info", s_info, as_dict(info(i, RIGHT_ID, -F * B)), t, t)
            lh = h + 1 if kind == "refused" else None
            wr.write_message("/stereo/left/image_rect", s_img, as_dict(image(i, LEFT_ID, left, "rgb8", lh)), t, t)
            if kind != "left_only":
                wr.write_message("/stereo/right/image_rect", s_img, as_dict(image(i, RIGHT_ID, right, "rgb8")), t + 1000, t + 1000)
            frames.append({"i": i, "kind": kind, "sec": stamp(i)[0], "nanosec": stamp(i)[1], "log_time": t})
        wr.finish()

    # compressed.mcap: the pair's PNG files as sensor_msgs/CompressedImage
    from mcap.writer import CompressionType

    with open(out / "compressed.mcap", "wb") as f:
        wr = Ros2Writer(f, compression=CompressionType.LZ4)
        s_c = wr.register_msgdef("sensor_msgs/msg/CompressedImage", msgdef("sensor_msgs/msg/CompressedImage"))
        s_info = wr.register_msgdef("sensor_msgs/msg/CameraInfo", msgdef("sensor_msgs/msg/CameraInfo"))
        for i in range(2):
            t = ns(i)
            wr.write_message("/cam/left/camera_info", s_info, as_dict(info(i, LEFT_ID, 0.0)), t, t)
            wr.write_message("/cam/right/camera_info", s_info, as_dict(info(i, RIGHT_ID, -F * B)), t, t)
            for topic, fid, png in (("/cam/left/image_rect/compressed", LEFT_ID, left_png), ("/cam/right/image_rect/compressed", RIGHT_ID, right_png)):
                wr.write_message(topic, s_c, as_dict(Comp(header=header(i, fid), format="png", data=np.frombuffer(png.read_bytes(), np.uint8))), t, t)
        wr.finish()

    # foxglove.mcap: Foxglove's protobuf CompressedImage + CameraCalibration
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap_protobuf.writer import Writer as PbWriter

    with open(out / "foxglove.mcap", "wb") as f:
        wr = PbWriter(f)
        for i in range(2):
            t = ns(i)
            for side, fid, png, tx in (("left", LEFT_ID, left_png, 0.0), ("right", RIGHT_ID, right_png, -F * B)):
                cal = CameraCalibration(frame_id=fid, width=w, height=h, distortion_model="plumb_bob", D=[0.0] * 5,
                                        K=[F, 0, cx, 0, F, cy, 0, 0, 1.0], R=list(np.eye(3).ravel()),
                                        P=[F, 0, cx, tx, 0, F, cy, 0, 0, 0, 1.0, 0])
                cal.timestamp.FromNanoseconds(t)
                wr.write_message(f"/{side}/calibration", cal, log_time=t, publish_time=t)
                img = CompressedImage(frame_id=fid, data=png.read_bytes(), format="png")
                img.timestamp.FromNanoseconds(t)
                wr.write_message(f"/{side}/image", img, log_time=t, publish_time=t)
        wr.finish()

    # bag/: a rosbag2 folder with MCAP storage, bgr8 pictures
    from rosbags.rosbag2 import StoragePlugin, Writer

    with Writer(out / "bag", version=8, storage_plugin=StoragePlugin.MCAP) as bag:
        conns = {
            topic: bag.add_connection(topic, typ, typestore=ts)
            for topic, typ in (("/stereo/left/image_rect", Img.__msgtype__), ("/stereo/right/image_rect", Img.__msgtype__),
                               ("/stereo/left/camera_info", Info.__msgtype__), ("/stereo/right/camera_info", Info.__msgtype__))
        }
        for i in range(2):
            t = ns(i)
            bag.write(conns["/stereo/left/camera_info"], t, ts.serialize_cdr(info(i, LEFT_ID, 0.0), Info.__msgtype__))
            bag.write(conns["/stereo/right/camera_info"], t, ts.serialize_cdr(info(i, RIGHT_ID, -F * B), Info.__msgtype__))
            bag.write(conns["/stereo/left/image_rect"], t, ts.serialize_cdr(image(i, LEFT_ID, left[:, :, ::-1], "bgr8"), Img.__msgtype__))
            bag.write(conns["/stereo/right/image_rect"], t, ts.serialize_cdr(image(i, RIGHT_ID, right[:, :, ::-1], "bgr8"), Img.__msgtype__))

    # raw.mcap: distorted, unrectified pictures of the same scene and their raw CameraInfo
    raw_cams = {
        "left": (np.array([[F, 0, cx + 4.0], [0, F, cy - 3.0], [0, 0, 1]]), [-0.18, 0.04, 0.001, -0.0008, 0.0], rot(0.012, -0.008)),
        "right": (np.array([[F * 1.01, 0, cx - 3.0], [0, F * 1.01, cy + 2.0], [0, 0, 1]]), [-0.16, 0.03, -0.0006, 0.001, 0.0], rot(-0.01, 0.006)),
    }
    with open(out / "raw.mcap", "wb") as f:
        wr = Ros2Writer(f)
        s_img = wr.register_msgdef("sensor_msgs/msg/Image", msgdef("sensor_msgs/msg/Image"))
        s_info = wr.register_msgdef("sensor_msgs/msg/CameraInfo", msgdef("sensor_msgs/msg/CameraInfo"))
        for side, px, tx, fid in (("left", left, 0.0, LEFT_ID), ("right", right, -F * B, RIGHT_ID)):
            k, d, r = raw_cams[side]
            raw_px = distorted(px, k, np.array(d), r, F, cx, cy)
            Image.fromarray(raw_px).save(out / f"raw_{side}.png")
            write_camera_info_yaml(out / f"raw_{side}.yaml", f"stereo/{side}", w, h, k, d, r,
                                   [F, 0, cx, tx, 0, F, cy, 0, 0, 0, 1.0, 0])
            for i in range(2):
                t = ns(i)
                cam = info(i, fid, tx)
                cam.k, cam.d, cam.r = k.ravel(), np.array(d), r.ravel()
                wr.write_message(f"/stereo/{side}/camera_info", s_info, as_dict(cam), t, t)
                wr.write_message(f"/stereo/{side}/image_raw", s_img, as_dict(image(i, fid, raw_px, "rgb8")), t, t)
        wr.finish()

    (out / "calib.json").write_text(json.dumps({"focal_px": F, "baseline_m": B, "cx": cx, "cy": cy, "width": w, "height": h,
                                                "left_frame_id": LEFT_ID, "frames": frames}))


if __name__ == "__main__":
    main()
