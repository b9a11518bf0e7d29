"""QR front-end: decode QR codes in a capture and locate them in 3D.

    from posegraph_map.qr import detect_codes
    result = detect_codes(color_rgb, intrinsics, depth, capture_id=3)
    for obs in result.observations: ...

zxing-cpp lives in ``zxing_decoder``, OpenCV's detectors in ``opencv_decoder``.
"""

from posegraph_map.qr.config import QRConfig
from posegraph_map.qr.detect import Code2D, DetectionResult, Rejected, decode_image, detect_codes, to_gray
from posegraph_map.qr.locate import Location, locate_code

__all__ = [
    "Code2D", "DetectionResult", "Location", "QRConfig", "Rejected",
    "decode_image", "detect_codes", "locate_code", "to_gray",
]
