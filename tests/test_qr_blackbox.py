"""The QR decoder on ZXing's real black-box photos: at least plain zxing-cpp's counts, no wrong text."""

from __future__ import annotations

from pathlib import Path

import cv2
import pytest

from posegraph_map.qr import detect_codes

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "zxing_qr"

# minimum counts: what plain zxing-cpp 3.1 read_barcodes reads (the folder's README)
MINIMUM = {
    "qrcode-1": 16,
    "qrcode-2": 49,
    "qrcode-3": 28,
    "qrcode-4": 31,
    "qrcode-5": 16,
    "qrcode-6": 15,
    "_removed_in_2026": 28,
}
# images that really hold a second code besides the expected one
SECOND_CODE = {"qrcode-2/16.png": "[外側QRコード]"}  # the 'double QR': an inner code inside an outer one


def _images(folder: Path):
    for path in sorted(folder.rglob("*")):
        if path.suffix.lower() in (".png", ".jpg", ".jpeg") and path.with_suffix(".txt").is_file():
            yield path, path.with_suffix(".txt").read_bytes().decode("utf-8")


def _read_rgb(path: Path):
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert bgr is not None, path
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


@pytest.mark.parametrize("name", sorted(MINIMUM))
def test_blackbox_set(name: str) -> None:
    folder = DATA / name
    if not folder.is_dir():
        pytest.skip(f"{folder} not available")
    read, wrong, total = 0, [], 0
    for path, expected in _images(folder):
        total += 1
        result = detect_codes(_read_rgb(path))
        texts = [o.text for o in result.observations]
        read += expected in texts
        key = f"{path.parent.name}/{path.name}"
        for text in texts:
            if text != expected and not text.startswith(SECOND_CODE.get(key, "\0")):
                wrong.append((key, text[:40]))
    assert wrong == []
    assert read >= MINIMUM[name], f"{name}: read {read}/{total}"


def test_multi_code_image_reads_all_four() -> None:
    path = DATA / "multi-qrcode-1" / "1.png"
    if not path.is_file():
        pytest.skip(f"{path} not available")
    expected = (DATA / "multi-qrcode-1" / "1.expected.txt").read_text(encoding="utf-8").split("\n")
    expected = [e for e in expected if e]
    result = detect_codes(_read_rgb(path))
    texts = sorted(o.text for o in result.observations)
    assert texts == sorted(expected)
    assert set(result.timings) >= {"zxing", "mask_retry", "candidates", "opencv", "corners", "locate", "total"}
