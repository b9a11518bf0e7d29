"""The flattened OpenCV pass on ZXing's real photos at low contrast (grey print, dim light), and a payload
OpenCV's binding cannot turn into a str. Skipped when ../shared/data/zxing_qr is absent."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from posegraph_map.qr import QRConfig, detect_codes
from posegraph_map.qr.opencv_decoder import Flatten, detect_and_decode

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "zxing_qr"
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason="ZXing's photos (../shared/data/zxing_qr) are absent")


def _low_contrast(path: Path, span: float, mean: float, rng: np.random.Generator) -> np.ndarray:
    """The photo's grey levels squeezed to ``span`` (2nd-98th percentile) about ``mean``, seeded noise sigma 3."""
    g = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    v = mean + (g - g.mean()) * span / max(1.0, float(np.percentile(g, 98) - np.percentile(g, 2)))
    return np.clip(v + rng.normal(0.0, 3.0, v.shape), 0, 255).astype(np.uint8)


def _expected(path: Path) -> str:
    return path.with_suffix(".txt").read_bytes().decode("utf-8")


def test_flattened_opencv_pass_decodes_what_the_whole_image_pass_does_at_low_contrast() -> None:
    rng = np.random.default_rng(16)
    photos = sorted((DATA / "qrcode-1").glob("*.png"))[:8]  # the first eight of one set, not chosen by result
    assert len(photos) == 8
    whole_right = 0
    for path in photos:
        for span, mean in ((40, 128), (40, 70), (60, 190)):
            gray = _low_contrast(path, span, mean, rng)
            whole = {r.text for r in detect_and_decode(gray)}
            flat = {r.text for r in detect_and_decode(gray, Flatten())}
            assert (_expected(path) in whole) <= (_expected(path) in flat), (path.name, span, mean)
            whole_right += _expected(path) in whole
    assert whole_right >= 4  # OpenCV reads many of them whole: the comparison is not of misses


@pytest.mark.parametrize("mean", [128, 190])
def test_cascade_reads_a_grey_code_only_opencv_can(mean: int) -> None:
    path = DATA / "qrcode-2" / "13.png"  # zxing-cpp cannot read it at span 40; OpenCV on the whole image can
    on = QRConfig()
    off = on.model_copy(update={"decode": on.decode.model_copy(update={"opencv_flatten": False})})
    read_whole = 0
    for seed in range(6):
        gray = _low_contrast(path, 40, mean, np.random.default_rng(seed))
        whole = _expected(path) in [o.text for o in detect_codes(gray, config=off).observations]
        flat = _expected(path) in [o.text for o in detect_codes(gray, config=on).observations]
        assert whole <= flat, seed
        read_whole += whole
    assert read_whole >= 1  # the whole-image cascade reads it on some noise draws: there is something to lose


def test_non_utf8_payload_does_not_raise() -> None:
    gray = cv2.imread(str(DATA / "qrcode-2" / "31.png"), cv2.IMREAD_GRAYSCALE)
    for flatten in (None, Flatten()):
        assert isinstance(detect_and_decode(gray, flatten), list)  # OpenCV's binding raised UnicodeDecodeError
    detect_codes(gray, config=QRConfig())
