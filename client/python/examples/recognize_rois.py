#!/usr/bin/python3
"""Recognizes each region of interest of a camera frame.

    odufinder rois cloud.pcd --json > rois.json      # the table-top ROIs (C++ / PCL side)
    odufinder rois cloud.pcd --annotate frame.png    # or any colour frame they belong to
    /usr/bin/python3 recognize_rois.py frame.png rois.json --server HOST:PORT

Each ROI (x, y, width, height in frame pixels) is cropped from the frame as a numpy array and
sent as is; one line per ROI: its box and the best accepted label, or "unknown".
Needs PYTHONPATH at the odufinder package (built: build/dev/client/python; installed: found)
and python3-opencv for reading the frame.
"""

import argparse
import json
import sys

import cv2

import odufinder


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("frame", help="the colour image the ROIs were extracted from")
    ap.add_argument("rois", help="`odufinder rois --json` output (or {\"rois\": [{x,y,width,height}]})")
    ap.add_argument("--server", default="localhost:50051", help="HOST[:PORT] (default port 50051)")
    ap.add_argument("--token-file", help="a bearer token for a server with --auth-tokens")
    ap.add_argument("--tls-ca", help="the site CA (PEM) for a TLS server")
    ap.add_argument("--robot-id", default="", help="this robot, for the server's logs")
    ap.add_argument("--json", action="store_true", help="one JSON array of answers")
    a = ap.parse_args()

    frame = cv2.imread(a.frame)
    if frame is None:
        print(f"cannot read {a.frame} as an image", file=sys.stderr)
        return 3
    with open(a.rois) as f:
        rois = json.load(f)["rois"]
    token = None
    if a.token_file:
        with open(a.token_file) as f:
            token = f.read().rstrip("\n")
    answers = []
    with odufinder.Client(a.server, token=token, tls_ca=a.tls_ca) as client:
        for i, r in enumerate(rois):
            x, y = max(0, r["x"]), max(0, r["y"])
            crop = frame[y:r["y"] + r["height"], x:r["x"] + r["width"]]
            if crop.size == 0:
                print(f"ROI {i + 1} lies outside the {frame.shape[1]}x{frame.shape[0]} frame",
                      file=sys.stderr)
                return 3
            try:
                rec = client.recognize(crop, robot_id=a.robot_id)
            except odufinder.Error as e:
                print(f"ROI {i + 1}: {e}", file=sys.stderr)
                return 1
            best = rec.best
            answers.append({"roi": i + 1, "box": [r["x"], r["y"], r["width"], r["height"]],
                            "label": best.label if best else None,
                            "confidence": best.confidence if best else None})
            if not a.json:
                what = f"{best.label} ({best.confidence:.2f})" if best else "unknown"
                print(f"ROI {i + 1} at {r['x']},{r['y']} {r['width']}x{r['height']}: {what}")
    if a.json:
        print(json.dumps(answers, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
