#!/usr/bin/env python3
"""Independent readers of a sanerf training segment (run by .ci/run).

1. The Python `mcap` + `mcap-protobuf-support` packages decode every message of the
   segment from the schemas stored in it: losses, metrics, poses, transforms, StageEnd marks.
   The render stage's keypoint cloud (finite points in front of the reference camera) and
   images, the trajectory and the log lines are there.
2. `rerun mcap convert` (PyPI rerun-sdk==0.36.3) turns it into an .rrd that names the pose
   and metric channels, with the keypoint cloud as Points3D, the trajectory as
   InstancePoses3D and the log as TextLog.

Usage: check_train_segment.py RUN_DIR/03_train.seg000.mcap
Prints one JSON line with what it checked; exits 1 on any failure.
"""
import json
import math
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main() -> int:
    path = Path(sys.argv[1])
    counts: dict[str, int] = {}
    marks = 0
    n_poses = None
    points = 0
    renders = 0
    log_lines: list[str] = []
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "sanerf"
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if schema.name == "sanerf.Scalar" and channel.topic.startswith("/loss/"):
                assert math.isfinite(decoded.value), (channel.topic, decoded.value)
            if channel.topic == "/metrics/poses":
                n_poses = len(decoded.poses)
                for p in decoded.poses:
                    q = p.orientation
                    assert abs(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w - 1.0) < 1e-3
            if schema.name == "sanerf.StageEnd":
                marks += 1
            if channel.topic == "/render/keypoints3d":
                names = [f.name for f in decoded.fields]
                assert names == ["x", "y", "z", "red", "green", "blue", "alpha"], names
                n = len(decoded.data) // decoded.point_stride
                for k in range(n):
                    x, y, z = struct.unpack_from("<3f", decoded.data, k * decoded.point_stride)
                    assert all(map(math.isfinite, (x, y, z))) and z > 0, (x, y, z)
                points += n
            if channel.topic.startswith("/render/cam") and channel.topic.endswith("/rgb"):
                assert decoded.encoding == "rgb8"
                assert len(decoded.data) == decoded.width * decoded.height * 3
                renders += 1
            if channel.topic == "/pipeline/log":
                log_lines.append(decoded.message)
    for topic in ("/loss/total", "/loss/pr", "/loss/l3d", "/metrics/poses", "/metrics/train_psnr"):
        assert counts.get(topic, 0) > 0, (topic, counts)
    assert marks >= 1, "no StageEnd mark"
    assert n_poses and n_poses > 0
    assert points > 0, "no keypoint points"
    assert renders >= 3, ("renders", renders)
    assert any(l.startswith("step 0: loss") for l in log_lines), log_lines
    assert counts.get("/pose_net/trajectory", 0) > 0, counts

    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "train.rrd"
        subprocess.run(["rerun", "mcap", "convert", str(path), "-o", str(rrd)], check=True, capture_output=True)
        printed = subprocess.run(["rerun", "rrd", "print", str(rrd)], check=True, capture_output=True, text=True)
        text = printed.stdout + printed.stderr
    missing = [t for t in ("/metrics/poses", "/loss/total") if t not in text]
    # Rerun's MCAP importer maps the Foxglove schemas to archetypes (DESIGN.md §2).
    for topic, archetype in (
        ("/render/keypoints3d", "Points3D:positions"),
        ("/pose_net/trajectory", "InstancePoses3D:translations"),
        ("/pipeline/log", "TextLog:text"),
    ):
        if not any(topic in line and archetype in line for line in text.splitlines()):
            missing.append(f"{topic} as {archetype}")
    if missing:
        print(text[:4000], file=sys.stderr)
        print(json.dumps({"ok": False, "missing": missing}))
        return 1
    print(json.dumps({"ok": True, "file": str(path), "messages": counts, "marks": marks, "cameras": n_poses,
                      "keypoint_points": points, "renders": renders, "log_lines": len(log_lines)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
