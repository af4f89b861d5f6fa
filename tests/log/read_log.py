"""Reads an output log back with the third-party readers (mcap's indexed reader, mcap-ros2-support's
CDR decoder) and prints what the test checks as JSON; float32 images go to ARRAYS/<topic>_<log time>.npy.

    python tests/log/read_log.py OUT.mcap ARRAYS
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def main() -> None:
    path, arrays = Path(sys.argv[1]), Path(sys.argv[2])
    arrays.mkdir(parents=True, exist_ok=True)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None, "no summary section"
        out: dict = {
            "profile": reader.get_header().profile,
            "chunks": len(summary.chunk_indexes),
            "compression": sorted({c.compression for c in summary.chunk_indexes}),
            "statistics_messages": summary.statistics.message_count if summary.statistics else None,
            "metadata": {m.name: dict(m.metadata) for m in reader.iter_metadata()},
            "topics": {},
            "messages": [],
        }
        for ch in summary.channels.values():
            s = summary.schemas[ch.schema_id]
            out["topics"][ch.topic] = {"schema": s.name, "schema_encoding": s.encoding,
                                       "encoding": ch.message_encoding, "count": summary.statistics.channel_message_counts.get(ch.id, 0)}
        # the indexed reader seeks through the chunk indexes, so reading every message checks them too
        for schema, channel, message, m in reader.iter_decoded_messages():
            row = {"topic": channel.topic, "log_time": message.log_time, "schema": schema.name}
            header = getattr(m, "header", None)
            if header is not None:
                row.update(sec=header.stamp.sec, nanosec=header.stamp.nanosec, frame_id=header.frame_id)
            img = m.image if schema.name == "stereo_msgs/msg/DisparityImage" else m
            if schema.name in ("sensor_msgs/msg/Image", "stereo_msgs/msg/DisparityImage"):
                row.update(encoding=img.encoding, width=img.width, height=img.height, step=img.step, bigendian=img.is_bigendian)
                data = bytes(img.data)
                if img.encoding == "32FC1":
                    a = np.frombuffer(data, "<f4").reshape(img.height, img.width)
                    np.save(arrays / f"{channel.topic.strip('/').replace('/', '_')}_{message.log_time}.npy", a)
                else:
                    row["values"] = sorted(set(data))[:16]
            if schema.name == "stereo_msgs/msg/DisparityImage":
                row.update(f=m.f, t=m.t, min_disparity=m.min_disparity, max_disparity=m.max_disparity, delta_d=m.delta_d)
            if schema.name == "sensor_msgs/msg/PointCloud2":
                fields = [(fl.name, fl.offset, fl.datatype, fl.count) for fl in m.fields]
                row.update(fields=[fl[0] for fl in fields], width=m.width, height=m.height, point_step=m.point_step,
                           is_dense=m.is_dense)
                pts = np.frombuffer(bytes(m.data), "<f4").reshape(-1, m.point_step // 4)[:, :3]
                np.save(arrays / f"{channel.topic.strip('/').replace('/', '_')}_{message.log_time}.npy", np.ascontiguousarray(pts))
            if schema.name == "sensor_msgs/msg/CameraInfo":
                row.update(k=list(m.k), p=list(m.p), width=m.width, height=m.height)
            if schema.name == "diagnostic_msgs/msg/DiagnosticArray":
                s = m.status[0]
                row.update(level=int.from_bytes(s.level, "little") if isinstance(s.level, bytes) else int(s.level),
                           message=s.message, values={kv.key: kv.value for kv in s.values})
            out["messages"].append(row)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
