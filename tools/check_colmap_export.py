#!/usr/bin/env python3
"""pycolmap reads a COLMAP model exported by sanerf (run by .ci/run after `cargo test`).

Usage: check_colmap_export.py DIR   (DIR holds sparse/0/ and expected.json, as tests/export.rs writes)
Checks every image's world_from_camera and PINHOLE parameters within 1e-6; prints one JSON line.
"""
import json
import sys
from pathlib import Path

import numpy as np
import pycolmap


def main() -> int:
    root = Path(sys.argv[1])
    expected = json.loads((root / "expected.json").read_text())["images"]
    rec = pycolmap.Reconstruction(str(root / "sparse/0"))
    by_name = {img.name: img for img in rec.images.values()}
    worst = 0.0
    for e in expected:
        img = by_name[e["name"]]
        cfw = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
        m = np.vstack([cfw.matrix(), [0, 0, 0, 1]])
        c2w = np.linalg.inv(m)[:3]
        worst = max(worst, float(np.abs(c2w - np.asarray(e["c2w"])).max()))
        cam = rec.cameras[img.camera_id]
        worst = max(worst, float(np.abs(np.asarray(cam.params) - np.asarray(e["params"])).max()))
    ok = len(by_name) == len(expected) and worst < 1e-6
    print(json.dumps({"ok": ok, "images": len(by_name), "max_abs_diff": worst, "pycolmap": pycolmap.__version__}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
