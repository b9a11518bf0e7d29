"""ZXing's real QR photos degraded, the QR cascade with ``qr.decode.opencv_flatten`` on and off.

    python -m benchmarks.qr_contrast_check [--data ../shared/data/zxing_qr]

The reviewer's stress check of issue 16's flattening (stop 16), kept as a command: every photo with an
expected text is (a) reduced to a grey-level span of 40, 60 or 90 (2nd-98th percentile) about a mean of
70, 128 or 190 (grey print, dim light, dark or bright paint), and (b) shrunk to 0.35 or 0.6 and pasted
into a 1280x720 plain wall (far codes), at span 60 or 255; seeded noise (sigma 3) on each. Per variant:
the right texts of ``detect_codes`` with the flattening on and off (and wrong texts), and of the raw
OpenCV pass (``opencv_decoder.detect_and_decode``) flattened and on the whole image, with its quads;
then every (photo, variant) where the cascade's answer differs. The photos are not in the repository
(../shared/data).
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

import cv2
import numpy as np

DEFAULT_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "zxing_qr"


def variants(g: np.ndarray):
    g = g.astype(np.float32)
    for span in (40, 60, 90):
        for mean in (70, 128, 190):
            yield f"span{span}_mean{mean}", mean + (g - g.mean()) * span / max(1.0, float(np.percentile(g, 98) - np.percentile(g, 2)))
    for scale in (0.35, 0.6):
        for span in (60, 255):
            small = cv2.resize(g, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            small = 128 + (small - small.mean()) * span / max(1.0, float(np.percentile(small, 98) - np.percentile(small, 2)))
            canvas = np.full((720, 1280), float(np.median(small)), np.float32)
            h, w = small.shape
            if h >= 720 or w >= 1280:
                continue
            y, x = 300 - h // 2 if h < 600 else 0, 700 - w // 2 if w < 1200 else 0
            canvas[y:y + h, x:x + w] = small
            yield f"far{scale}_span{span}", canvas


def main(argv: list[str] | None = None) -> int:
    from posegraph_map.qr import QRConfig, detect_codes
    from posegraph_map.qr import opencv_decoder as od

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    data = parser.parse_args(argv).data
    on = QRConfig()
    off = on.model_copy(update={"decode": on.decode.model_copy(update={"opencv_flatten": False})})
    rng = np.random.default_rng(0)
    paths = sorted(p for p in data.rglob("*") if p.suffix.lower() in (".png", ".jpg") and p.with_suffix(".txt").is_file())
    res: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    diffs = []
    for p in paths:
        exp = p.with_suffix(".txt").read_bytes().decode("utf-8")
        g0 = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        for name, v in variants(g0):
            img = np.clip(v + rng.normal(0, 3, v.shape), 0, 255).astype(np.uint8)
            a = [o.text for o in detect_codes(img, config=on).observations]
            b = [o.text for o in detect_codes(img, config=off).observations]
            try:
                ca, cb = od.detect_and_decode(img, od.Flatten()), od.detect_and_decode(img)
            except Exception:
                ca = cb = []
            c = res[name]
            c["imgs"] += 1
            c["on"] += exp in a
            c["off"] += exp in b
            c["on_wrong"] += sum(t != exp for t in a)
            c["off_wrong"] += sum(t != exp for t in b)
            c["cv_flat"] += any(r.text == exp for r in ca)
            c["cv_whole"] += any(r.text == exp for r in cb)
            c["cv_flat_quads"] += len(ca)
            c["cv_whole_quads"] += len(cb)
            if (exp in a) != (exp in b):
                diffs.append((str(p.relative_to(data)), name, exp in a, exp in b))
    for k, c in sorted(res.items()):
        print(f"{k:20s} imgs {c['imgs']:3d} | cascade right on {c['on']:3d} off {c['off']:3d} (wrong {c['on_wrong']}/{c['off_wrong']}) | "
              f"raw OpenCV right flat {c['cv_flat']:3d} whole {c['cv_whole']:3d}, quads {c['cv_flat_quads']}/{c['cv_whole_quads']}")
    print("cascade differences (img, variant, on, off):")
    for d in diffs:
        print(d)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
