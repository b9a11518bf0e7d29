"""``python -m benchmarks [--quick] [--out BENCHMARKS.md]``: regenerate BENCHMARKS.md and its plots."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from benchmarks.harness import DEFAULT_CACHE, REPO, BenchOptions, run_benchmark


def options_from(quick: bool, out: Path | None, cache: Path | None, plots: Path | None, seed: int, workers: int,
                 scaling: str | None, extra_scaling: str | None = None, accuracy_only: bool = False,
                 seeds: str | None = None, seeds_only: bool = False) -> BenchOptions:
    kw: dict = {"seed": seed, "workers": workers, "cache": cache or DEFAULT_CACHE, "accuracy_only": accuracy_only,
                "seeds_only": seeds_only}
    if seeds:
        kw["extra_seeds"] = tuple(int(x) for x in seeds.split(",") if x)
    if extra_scaling:
        kw["extra_scaling"] = tuple((int(n), res) for n, res in (item.split("@") for item in extra_scaling.split(",") if item))
    if out is not None:
        kw["out"] = out
    kw["plots_dir"] = plots if plots is not None else Path(kw.get("out", REPO / "BENCHMARKS.md")).resolve().parent / "docs" / "benchmarks"
    if scaling is not None:
        kw["scaling_captures"] = tuple(int(x) for x in scaling.split(",") if x)
    return BenchOptions.quick_options(**kw) if quick else BenchOptions(**kw)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks",
        description="Run the posegraph-map benchmark (accuracy vs seed / OpenCV / Open3D, ablations, scaling) "
        "and write BENCHMARKS.md with plots in docs/benchmarks/.",
    )
    ap.add_argument("--quick", action="store_true", help="paper scenario only, scaling at 25 and 100 captures (minutes)")
    ap.add_argument("--out", type=Path, default=None, help="markdown file to write (default: BENCHMARKS.md in the repo)")
    ap.add_argument("--plots", type=Path, default=None, help="folder for the PNG plots (default: docs/benchmarks beside --out)")
    ap.add_argument("--cache", type=Path, default=None, help=f"simulated sessions and raw results (default {DEFAULT_CACHE})")
    ap.add_argument("--seed", type=int, default=0, help="simulator seed")
    ap.add_argument("--workers", type=int, default=2, help="worker processes of the pipeline")
    ap.add_argument("--scaling", default=None, help="comma-separated capture counts of the scaling points, e.g. 25,100")
    ap.add_argument("--extra-scaling", default=None,
                    help="extra scaling points at another colour resolution, e.g. 1000@640x480 (cheaper to simulate)")
    ap.add_argument("--accuracy-only", action="store_true",
                    help="only the accuracy scenarios: rewrite their sections (and the per-seed section) of the existing "
                    "file, keep every other section")
    ap.add_argument("--seeds", default=None,
                    help="comma-separated further simulator seeds of each accuracy scenario (posegraph-map and the paper's "
                    "method only), e.g. 1,2,3: the per-seed section")
    ap.add_argument("--seeds-only", action="store_true",
                    help="with --seeds: only the per-seed points (posegraph-map and the paper's method), the base seed "
                    "too when listed (e.g. --seeds 0,1,2,3 --seeds-only: the per-seed section alone)")
    ap.add_argument("--merge-results", type=Path, nargs="*", default=None,
                    help="with --from-results: further results.json files whose accuracy points are added first")
    ap.add_argument("--from-results", type=Path, default=None,
                    help="only rewrite the report from an earlier run's results.json (in CACHE/results/)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    opts = options_from(args.quick, args.out, args.cache, args.plots, args.seed, args.workers, args.scaling, args.extra_scaling,
                        args.accuracy_only, args.seeds, args.seeds_only)
    if args.from_results is not None:
        import json

        from benchmarks.report import write_report

        results = json.loads(args.from_results.read_text())
        for extra in args.merge_results or ():
            more = json.loads(Path(extra).read_text())
            results["accuracy"].update(more.get("accuracy", {}))
            for scenario, seeds in more.get("accuracy_seeds", {}).items():
                results.setdefault("accuracy_seeds", {}).setdefault(scenario, {}).update(seeds)
            extra_seeds = sorted({*results["meta"]["options"].get("extra_seeds", ()), *more["meta"]["options"].get("extra_seeds", ())})
            results["meta"]["options"]["extra_seeds"] = extra_seeds
        if opts.accuracy_only:
            from benchmarks.report import write_accuracy_sections

            write_accuracy_sections(results, opts.out, opts.plots_dir)
        else:
            write_report(results, opts.out, opts.plots_dir)
        return 0
    run_benchmark(opts)
    return 0
