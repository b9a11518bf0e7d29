"""The stages of ``pipeline.refine``, one module each, typed inputs and outputs (dataclasses).

session -> ``front_end`` (QR codes, clouds) -> ``arm_priors`` (hand poses, FK checks)
-> ``icp_edges`` -> ``graph`` (factor graph, arm self-calibration) -> ``fusion`` (TSDF)
-> ``relocation`` (codes seen without depth) -> ``flags`` (per-capture warnings);
``outputs`` and ``report`` are what ``pipeline.run`` writes. No stage touches the disk
except to read the session's images.
"""
