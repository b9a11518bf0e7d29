"""The QR cascade with and without ``qr.decode.opencv_flatten``: the same codes, and the OpenCV pass's time.

    python -m benchmarks.qr_flatten_check SESSION [SESSION ...]

For every capture the colour image is decoded by ``qr.detect.decode_image`` twice, flattened and on
the whole image; a capture differs when any code's text, decoder path or corners differ. Prints, per
session, the captures, the codes decoded, the differing capture ids, and the seconds of the OpenCV
pass both ways (one process; the load average is printed too: the machine may be shared).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np


def check_session(session_dir: Path) -> dict:
    from posegraph_map.qr.config import QRConfig
    from posegraph_map.qr.detect import decode_image, to_gray
    from posegraph_map.session import load_session

    session = load_session(session_dir)
    on = QRConfig()
    off = on.model_copy(update={"decode": on.decode.model_copy(update={"opencv_flatten": False})})
    out = {"session": str(session_dir), "captures": 0, "codes": 0, "differ": [], "opencv_s_flat": 0.0, "opencv_s_whole": 0.0}
    for capture in session.captures:
        color, _ = session.decode_images(capture, *session.read_image_bytes(capture))
        gray = to_gray(color)
        a, ta = decode_image(gray, on)
        b, tb = decode_image(gray, off)
        out["captures"] += 1
        out["codes"] += len(a)
        out["opencv_s_flat"] += ta["opencv"]
        out["opencv_s_whole"] += tb["opencv"]
        same = len(a) == len(b) and all(
            x.text == y.text and x.decoder == y.decoder and np.array_equal(x.corners_px, y.corners_px) for x, y in zip(a, b)
        )
        if not same:
            out["differ"].append(capture.id)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sessions", nargs="+", type=Path)
    args = parser.parse_args(argv)
    differing = 0
    for session_dir in args.sessions:
        load = os.getloadavg()[0]
        r = check_session(session_dir)
        differing += len(r["differ"])
        print(f"{r['session']}: {r['captures']} captures, {r['codes']} codes, differing captures {r['differ'] or 'none'}; "
              f"OpenCV pass {r['opencv_s_whole']:.2f} s whole image -> {r['opencv_s_flat']:.2f} s flattened "
              f"(load {load:.1f} -> {os.getloadavg()[0]:.1f})", flush=True)
    return 1 if differing else 0


if __name__ == "__main__":
    raise SystemExit(main())
