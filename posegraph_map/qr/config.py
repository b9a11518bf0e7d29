"""Configuration of the QR front-end: one pydantic model, every field with its unit."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class DecodeConfig(BaseModel):
    """Which decoding and recovery steps run, and their limits."""

    model_config = ConfigDict(extra="forbid")

    text_mode: Literal["plain", "hri", "escaped"] = Field(
        "plain", description="How zxing-cpp turns the symbol's bytes into text; 'plain' gives the encoded text exactly."
    )
    try_rotate: bool = Field(True, description="zxing-cpp also searches 90/270-degree rotated codes.")
    try_downscale: bool = Field(True, description="zxing-cpp also scans downscaled copies (helps blurred, large codes).")
    try_invert: bool = Field(True, description="zxing-cpp also tries light-on-dark codes.")
    mask_and_retry: bool = Field(True, description="Paint every decoded code white and run zxing-cpp again.")
    max_mask_rounds: int = Field(3, ge=0, description="At most this many mask-and-retry rounds.")
    mask_grow: float = Field(0.12, ge=0.0, description="The mask covers the quad grown by this fraction of its size.")
    alt_binarizer: bool = Field(True, description="Retry the masked image with zxing-cpp's GlobalHistogram binarizer.")
    recover_candidates: bool = Field(
        True, description="Crop, rectify, denoise and upscale quads that were located but not decoded, and retry."
    )
    candidate_side_px: int = Field(
        300, ge=64, description="Side of the rectified candidate square (code without quiet zone), pixels."
    )
    candidate_margin: float = Field(
        0.25, ge=0.0, description="Quiet zone kept around a rectified candidate, fraction of the code's side."
    )
    max_candidates: int = Field(12, ge=0, description="At most this many candidates are retried per capture.")
    opencv_candidates: bool = Field(True, description="Also take candidate quads from OpenCV's QRCodeDetectorAruco.")
    opencv_fallback: bool = Field(
        True, description="Decode with OpenCV's QRCodeDetectorAruco where zxing-cpp found nothing."
    )
    opencv_flatten: bool = Field(
        True, description="Run OpenCV's detector with the areas far from any dark structure replaced by their blur "
        "(``opencv_decoder.featureless_flattened``): the same quads, its noise contours skipped; off = the whole image."
    )
    opencv_flat_contrast: int = Field(
        30, ge=1, le=255, description="Dark structure for ``opencv_flatten``: a pixel (3x3 mean) this many grey levels "
        "darker than its 31x31 mean at most (the cap of the noise-scaled threshold)."
    )
    opencv_flat_noise_sigmas: float = Field(
        5.0, ge=0.0, description="``opencv_flatten``'s dark-structure threshold: this many times the image's own pixel "
        "noise (``opencv_decoder.pixel_noise_sigma``), between ``opencv_flat_min_contrast`` and ``opencv_flat_contrast``."
    )
    opencv_flat_min_contrast: int = Field(
        8, ge=1, le=255, description="Floor of that threshold (OpenCV's own binarisation is 7 grey levels below its "
        "window's mean: a module it can see is kept)."
    )
    opencv_flat_margin_px: int = Field(
        64, ge=24, description="``opencv_flatten`` keeps the image within this many pixels of dark structure (at least "
        "the detector's largest threshold window, 23 px, plus a finder pattern), or 5 modules of the largest "
        "undecoded zxing candidate if wider."
    )
    upscale_small_image_px: int = Field(
        640, ge=0, description="Images whose longer side is below this are also tried upscaled 2x (0 = never)."
    )


class PlausibilityConfig(BaseModel):
    """Results outside these limits are dropped (and listed as rejected)."""

    model_config = ConfigDict(extra="forbid")

    min_area_px: float = Field(144.0, ge=0.0, description="Smallest quad area accepted, square pixels.")
    min_side_m: float = Field(0.005, gt=0.0, description="Smallest printed side length accepted once depth is known, metres.")
    max_side_m: float = Field(0.200, gt=0.0, description="Largest printed side length accepted once depth is known, metres.")
    max_side_ratio: float = Field(
        8.0, gt=1.0, description="Largest ratio between the longest and shortest side of the quad in the image."
    )


class CornerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    refinement: Literal["edges", "none"] = Field(
        "edges", description="'edges': fit the four outer edges and intersect them; 'none': decoder corners as they are."
    )
    gamma: float = Field(
        2.2, gt=0.0,
        description="Edges are located on the linearised image (I/255)**gamma (the camera's encoding gamma; "
        "sRGB-like: 2.2, linear sensor data: 1.0). Without it edges sit 0.2-0.3 px towards the light side.",
    )


class LocateConfig(BaseModel):
    """3D localisation from registered depth and the depth-noise model."""

    model_config = ConfigDict(extra="forbid")

    region_scale: float = Field(
        0.9, gt=0.0, le=1.6, description="Depth pixels are taken inside the quad scaled by this about its centre."
    )
    surface: Literal["plane", "quadric"] = Field(
        "quadric",
        description="Wall model around the code: 'plane' (fit inside the quad, normal from the wider region) or "
        "'quadric' (1/Z quadratic over the wider region; corners intersected with it; right on curved walls).",
    )
    normal_region_scale: float = Field(
        2.0, ge=0.0, le=6.0,
        description="The normal comes from the wall inside the quad scaled by this (0 or <= region_scale: same fit as the centre).",
    )
    normal_max_disagreement_deg: float = Field(
        15.0, gt=0.0, description="The wider fit's normal is used only within this angle of the code's own, degrees."
    )
    min_depth_pixels: int = Field(30, ge=3, description="Fewer valid depth pixels than this -> bearing-only.")
    min_depth_m: float = Field(0.1, ge=0.0, description="Depth below this is treated as invalid, metres.")
    max_depth_m: float = Field(10.0, gt=0.0, description="Depth above this is treated as invalid, metres.")
    ransac_iterations: int = Field(60, ge=1, description="RANSAC plane hypotheses before the least-squares refit.")
    ransac_seed: int = Field(0, description="Seed of the RANSAC sampler (results are deterministic).")
    outlier_sigmas: float = Field(3.5, gt=0.0, description="Inlier band of the plane fit, in depth-noise sigmas.")
    depth_subpixel: float = Field(0.08, gt=0.0, description="Stereo sub-pixel disparity noise of the depth camera, pixels.")
    depth_baseline_m: float = Field(0.050, gt=0.0, description="Stereo baseline of the depth camera, metres (D435: 50 mm).")
    depth_focal_px: float = Field(
        427.3, gt=0.0,
        description="Focal length of the depth imager in its streaming mode, pixels (D435 848x480: 427.3; 1280x720: 644.9).",
    )
    depth_correlated_fraction: float = Field(
        0.85, ge=0.0, le=1.0, description="Share of the per-pixel depth noise variance that is spatially correlated."
    )
    depth_correlation_px: float = Field(
        6.5, ge=0.0,
        description="Correlation length of the correlated depth noise in the colour image, pixels: the sigma L of the "
        "Gaussian blur of white noise with the same correlation (C(r) = exp(-r^2 / 4 L^2)). White noise interpolated "
        "bicubically from a grid of step s averages over a square like L = 0.33 s; 6.5 px is calibrated on the "
        "simulator's truth (24 px grid; mean chi2 of the centre 0.5-1.8 per axis).",
    )
    depth_sigma_floor_m: float = Field(
        0.0001, ge=0.0, description="Systematic depth error per observation that no averaging removes, metres."
    )
    bend_lateral_fraction: float = Field(
        0.15, ge=0.0,
        description="On a curved wall (quadric surface), sideways 1-sigma of the centre as a fraction of the bend "
        "(the corners' offset from the surface under their mean), dimensionless; measured on the simulator.",
    )
    center_sigma_m: float = Field(
        0.0, ge=0.0,
        description="1-sigma, in the wall plane, of the printed code's centre beyond the pixel noise (print, paper, "
        "texture sampling, bending on curved walls), metres.",
    )
    center_sigma_px: float = Field(
        0.1, gt=0.0,
        description="1-sigma of the centre pixel from the (edge-refined) corners, pixels. Calibrated on the simulator "
        "(posegraph-map simulate paper, seeds 0 and 1: mean chi2 per axis 0.4-1.7); ideal renders give 0.015 px.",
    )


class QRConfig(BaseModel):
    """Everything the QR front-end can be told; defaults are the measured best."""

    model_config = ConfigDict(extra="forbid")

    decode: DecodeConfig = Field(default_factory=DecodeConfig)
    plausibility: PlausibilityConfig = Field(default_factory=PlausibilityConfig)
    corners: CornerConfig = Field(default_factory=CornerConfig)
    locate: LocateConfig = Field(default_factory=LocateConfig)
