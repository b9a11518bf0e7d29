"""``posegraph-map detect-qr``: decode (and with depth, locate) the QR codes in images."""

from __future__ import annotations

import json
from pathlib import Path

import typer

HELP = """Decode the QR codes in one or more images and print what was found.

Without depth it prints each code's text, corners (pixel-centre convention, TL TR BR BL)
and which decoder path read it. With --depth (one per image, in order) and --session
(for the camera intrinsics) it also prints the 3D centre, normal and size.

Examples:

  posegraph-map detect-qr photo.png

  posegraph-map detect-qr a.png b.jpg --json

  posegraph-map detect-qr S/color/000012.png --depth S/depth/000012.png --session S --json
"""


def _vec(a) -> list | None:
    return None if a is None else [round(float(x), 6) for x in a]


def _code_json(obs) -> dict:
    out = {
        "text": obs.text,
        "corners": [[round(float(x), 3), round(float(y), 3)] for x, y in obs.corners_px],
        "center": [round(float(x), 3) for x in obs.center_px],
        "decoder": obs.decoder,
        "bearing_only": bool(obs.bearing_only),
    }
    if obs.ray_camera is not None and all(x == x for x in obs.ray_camera):  # NaN without intrinsics
        out["ray_camera"] = _vec(obs.ray_camera)
    if obs.p_camera is not None:
        out["p_camera"] = _vec(obs.p_camera)
        out["cov_p_camera"] = [[float(f"{x:.6g}") for x in row] for row in obs.cov_p_camera]
        out["normal_camera"] = _vec(obs.normal_camera)
        out["size_m"] = round(float(obs.size_m), 6)
    return out


def _human(path: str, result) -> str:
    lines = [f"{path}: {len(result.observations)} code(s) in {result.timings['total'] * 1000:.1f} ms"]
    for obs in result.observations:
        corners = " ".join(f"({x:.1f},{y:.1f})" for x, y in obs.corners_px)
        lines.append(f"  {obs.text!r}  [{obs.decoder}]  corners {corners}")
        if obs.p_camera is not None:
            sigma_mm = [f"{s * 1000:.2f}" for s in (obs.cov_p_camera.diagonal() ** 0.5)]
            p_mm = ", ".join(f"{x * 1000:.1f}" for x in obs.p_camera)
            n = ", ".join(f"{x:.3f}" for x in obs.normal_camera)
            lines.append(f"    centre ({p_mm}) mm  sigma ({', '.join(sigma_mm)}) mm  normal ({n})  side {obs.size_m * 1000:.1f} mm")
        elif obs.bearing_only and obs.ray_camera is not None and all(x == x for x in obs.ray_camera):
            lines.append("    no valid depth: bearing only, ray (" + ", ".join(f"{x:.4f}" for x in obs.ray_camera) + ")")
    for rej in result.rejected:
        lines.append(f"  rejected {rej.text!r} [{rej.decoder}]: {rej.reason}")
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    @app.command("detect-qr", help=HELP)
    def detect_qr(
        images: list[Path] = typer.Argument(..., help="Colour images (PNG/JPEG)."),
        depth: list[Path] = typer.Option(None, "--depth", help="Registered 16-bit depth PNG, one per image, in order."),
        session: Path = typer.Option(None, "--session", help="Session folder whose session.yaml gives the camera."),
        as_json: bool = typer.Option(False, "--json", help="One JSON object per line per image."),
    ) -> None:
        from posegraph_map.errors import InputError
        from posegraph_map.qr import detect_codes
        from posegraph_map.session import load_session, read_color_image, read_depth_image

        depth = depth or []
        camera = load_session(session, check_files=False).camera if session is not None else None
        if depth and camera is None:
            raise InputError(depth[0], "--depth needs --session for the camera intrinsics")
        if depth and len(depth) != len(images):
            raise InputError(depth[0], f"{len(depth)} depth image(s) given for {len(images)} colour image(s)")
        for k, image_path in enumerate(images):
            color = read_color_image(image_path, None)
            depth_image = read_depth_image(depth[k], None) if depth else None
            if camera is not None and color.shape[:2] != (camera.height, camera.width):
                raise InputError(
                    image_path, f"image is {color.shape[1]}x{color.shape[0]}, the session camera is {camera.width}x{camera.height}"
                )
            if depth_image is not None and depth_image.shape != color.shape[:2]:
                raise InputError(depth[k], f"depth is {depth_image.shape[1]}x{depth_image.shape[0]}, the colour image is "
                                 f"{color.shape[1]}x{color.shape[0]}")
            result = detect_codes(color, camera, depth_image, capture_id=k)
            if as_json:
                record = {
                    "image": str(image_path),
                    "codes": [_code_json(o) for o in result.observations],
                    "timings_ms": {key: round(v * 1000, 3) for key, v in result.timings.items()},
                }
                typer.echo(json.dumps(record, ensure_ascii=False))
            else:
                typer.echo(_human(str(image_path), result))
