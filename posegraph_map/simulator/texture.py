"""Wall texture as a function of wall coordinates (u, v): paint and printed QR codes.

Paint is low-texture on purpose: a faint large-scale shading (bilinear on a coarse random
grid), a fine grain (nearest on a fine random tile, wrapped), and darker vertical seams
between panels and between wall sections. QR codes are printed with a white 4-module
quiet zone; rows of a code run downwards (decreasing v), columns along increasing u.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posegraph_map.simulator.config import PaintConfig

QUIET_ZONE_MODULES = 4
PAPER_WHITE = 0.92
INK_BLACK = 0.05
GRAIN_TILE = 1024


def qr_modules(text: str) -> np.ndarray:
    """Module matrix (True = dark) of a QR code without quiet zone, from zxing-cpp."""
    import zxingcpp

    barcode = zxingcpp.create_barcode(text, zxingcpp.BarcodeFormat.QRCode)
    img = np.asarray(barcode.to_image(scale=1, add_quiet_zones=False))
    return img < 128


@dataclass
class PrintedCode:
    text: str
    size_m: float
    u_center_m: float
    v_center_m: float
    modules: np.ndarray  # n x n bool, True = dark

    @property
    def module_m(self) -> float:
        return self.size_m / self.modules.shape[0]

    @property
    def half_extent_m(self) -> float:
        """Half side of the printed square including the quiet zone."""
        return 0.5 * self.size_m + QUIET_ZONE_MODULES * self.module_m


class WallTexture:
    """Albedo (RGB, linear 0..1) at wall coordinates; deterministic for its seed."""

    def __init__(self, paint: PaintConfig, length_m: float, height_m: float, seams_u_m: np.ndarray, codes: list[PrintedCode], seed: int):
        rng = np.random.default_rng([seed, 7001])
        self.paint = paint
        self.rgb = np.asarray(paint.rgb, float)
        nu = int(np.ceil(length_m / paint.shading_scale_m)) + 3
        nv = int(np.ceil(height_m / paint.shading_scale_m)) + 3
        self.shading = rng.normal(0.0, 1.0, (nv, nu))
        self.grain = rng.normal(0.0, 1.0, (GRAIN_TILE, GRAIN_TILE)).astype(np.float32)
        self.seams_u_m = np.sort(np.asarray(seams_u_m, float))
        self.codes = codes

    # -- paint ------------------------------------------------------------------------
    def _shading(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        s = self.paint.shading_scale_m
        gu, gv = u / s + 1.0, v / s + 1.0
        iu = np.clip(np.floor(gu).astype(np.int64), 0, self.shading.shape[1] - 2)
        iv = np.clip(np.floor(gv).astype(np.int64), 0, self.shading.shape[0] - 2)
        fu, fv = np.clip(gu - iu, 0, 1), np.clip(gv - iv, 0, 1)
        # smoothstep weights: no visible grid lines
        fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
        g = self.shading
        top = g[iv, iu] * (1 - fu) + g[iv, iu + 1] * fu
        bot = g[iv + 1, iu] * (1 - fu) + g[iv + 1, iu + 1] * fu
        return top * (1 - fv) + bot * fv

    def _grain(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        c = self.paint.grain_cell_m
        iu = np.floor(u / c).astype(np.int64) % GRAIN_TILE
        iv = np.floor(v / c).astype(np.int64) % GRAIN_TILE
        return self.grain[iv, iu]

    def _seam(self, u: np.ndarray) -> np.ndarray:
        """0..1 darkening weight: a triangular profile of seam_width_m around each seam."""
        seams = self.seams_u_m
        if seams.size == 0 or self.paint.seam_width_m <= 0:
            return np.zeros_like(u)
        k = np.searchsorted(seams, u)
        lo = seams[np.clip(k - 1, 0, seams.size - 1)]
        hi = seams[np.clip(k, 0, seams.size - 1)]
        d = np.minimum(np.abs(u - lo), np.abs(u - hi))
        return np.clip(1.0 - d / (0.5 * self.paint.seam_width_m), 0.0, 1.0)

    def albedo(self, u: np.ndarray, v: np.ndarray, codes: list[PrintedCode] | None = None) -> np.ndarray:
        """M x 3 linear RGB albedo (float32) at wall coordinates (metres); ``codes`` limits the codes looked at."""
        u = np.asarray(u, float)
        v = np.asarray(v, float)
        out = np.empty((len(u), 3), np.float32)
        painted = np.ones(len(u), bool)
        for code in self.codes if codes is None else codes:
            self._print_code(code, u, v, out, painted)
        idx = np.flatnonzero(painted) if not painted.all() else slice(None)
        up, vp = u[idx], v[idx]
        p = self.paint
        grey = 1.0 + p.shading_amplitude * self._shading(up, vp) + p.grain_amplitude * self._grain(up, vp)
        grey *= 1.0 - p.seam_darkening * self._seam(up)
        out[idx] = grey[:, None] * self.rgb[None, :]
        return out

    @staticmethod
    def _print_code(code: PrintedCode, u: np.ndarray, v: np.ndarray, out: np.ndarray, painted: np.ndarray) -> None:
        h = code.half_extent_m
        inside = (np.abs(u - code.u_center_m) < h) & (np.abs(v - code.v_center_m) < h)
        if not np.any(inside):
            return
        idx = np.flatnonzero(inside)
        n = code.modules.shape[0]
        col = np.floor((u[idx] - (code.u_center_m - 0.5 * code.size_m)) / code.module_m).astype(np.int64)
        row = np.floor(((code.v_center_m + 0.5 * code.size_m) - v[idx]) / code.module_m).astype(np.int64)
        dark = np.zeros(idx.shape, bool)
        ok = (col >= 0) & (col < n) & (row >= 0) & (row < n)
        dark[ok] = code.modules[row[ok], col[ok]]
        out[idx] = np.where(dark[:, None], INK_BLACK, PAPER_WHITE)
        painted[idx] = False
