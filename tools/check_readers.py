#!/usr/bin/env python3
"""Independent readers of a sanerf stage file (run by .ci/run).

1. The Python `mcap` + `mcap-protobuf-support` packages decode every message
   of the file from the schemas stored in it.
2. `rerun mcap convert` (PyPI rerun-sdk==0.36.3) turns it into an .rrd, and
   `rerun rrd print` shows Image and Pinhole entities for every camera.

Usage: check_readers.py RUN_DIR/00_ingest.mcap
Prints one JSON line with what it checked; exits 1 on any failure.
"""
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main() -> int:
    path = Path(sys.argv[1])
    counts: dict[str, int] = {}
    cameras = set()
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == "sanerf", f"profile {header.profile!r}"
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[schema.name] = counts.get(schema.name, 0) + 1
            if schema.name == "foxglove.RawImage":
                assert decoded.encoding == "rgb8", decoded.encoding
                assert len(decoded.data) == decoded.width * decoded.height * 3
                cameras.add(decoded.frame_id)
            if schema.name == "sanerf.ImageManifest":
                assert len(decoded.images) > 0
                n_images = len(decoded.images)
            if schema.name == "sanerf.StageEnd":
                assert decoded.stage == "ingest", decoded.stage
    assert counts.get("foxglove.RawImage") == n_images, counts
    assert counts.get("foxglove.CameraCalibration") == n_images, counts
    assert counts.get("sanerf.StageEnd") == 1, counts

    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "ingest.rrd"
        subprocess.run(["rerun", "mcap", "convert", str(path), "-o", str(rrd)], check=True, capture_output=True)
        printed = subprocess.run(["rerun", "rrd", "print", str(rrd)], check=True, capture_output=True, text=True)
        text = printed.stdout + printed.stderr
    missing = []
    for cam in sorted(cameras):
        for what, column in (("image", "Image:buffer"), ("calibration", "Pinhole:image_from_camera")):
            line = re.compile(rf"- /ingest/{cam}/{what} - data columns: \[[^\]]*{re.escape(column)}")
            if not line.search(text):
                missing.append(f"/ingest/{cam}/{what}: {column}")
    if missing:
        print(text[:4000], file=sys.stderr)
        print(json.dumps({"ok": False, "missing": missing[:20]}))
        return 1
    print(json.dumps({"ok": True, "file": str(path), "messages": counts, "cameras": len(cameras)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
