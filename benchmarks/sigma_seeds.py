"""Sigma consistency over many seeds: is an axis's mean (error / sigma)^2 off by chance or by its sigma?

    python -m benchmarks.sigma_seeds CACHE [--scenario paper] [--seeds 0-7] [--frame identifiable]
    python -m benchmarks.sigma_seeds CACHE --seeds 4-7 --split 0-3   # the seeds chosen on, and held-out ones
    python -m benchmarks.sigma_seeds CACHE --seeds 0-7 --runs OUT8 OUT9  # and runs' report.json (posegraph-map run)

Reads the per-seed accuracy points the benchmark wrote (``CACHE/results-accuracy/accuracy-SCENARIO-sSEED.json``,
from ``python -m benchmarks --accuracy-only --seeds ... --seeds-only --cache CACHE``) and prints, per group and
axis of ``sigma_consistency``, the per-seed values, their mean and how likely a mean that far from 1 is for honest
sigmas (``chance``).

The argument: one seed's figure is the mean of ``e^2 / sigma^2`` over its items (a code, a camera; one for the
hand-eye). With honest sigmas each term has mean 1; the items of one seed share the seed's common errors (one
depth-scale draw, one registration), so a seed is worth between 1 and n independent chi-square(1) terms. With
``k`` of them a seed's figure is ``chi2_k / k`` and the mean of N seeds ``chi2_{Nk} / (Nk)``. ``k`` is taken
from the spread of the per-seed figures (``var = 2 m^2 / k``, at least 1, at most the items per seed: the codes
posegraph-map found, the captures, 1 for the hand-eye; uncapped for a run's report.json, which has no counts). The
``chance`` is the one-sided tail ``P(chi2_{Nk} / (Nk) <= mean)`` below 1 (above it: ``>=``); ``chance_k1`` the
same with ``k = 1`` (every item of a seed one draw: the most lenient reading). ``k`` from the spread of eight
seeds is itself noisy and errs high, so ``chance`` alone calls about 15 % of honest axes off at 0.05
(``tests/test_bench_sigma_seeds.py``); an axis below 0.05 in both is conservative (or overconfident) beyond
what the seeds' draws explain (honest axes: under 5 % of the time; sigmas twice too large: over 60 %). As
``k >= 1``, ``chance <= chance_k1`` wherever ``chance_k1`` is small (a mean far from 1; near 1 either can be the
larger), so that verdict is ``chance_k1``'s alone: ``chance`` says how much less likely such a mean is if a seed's
items were more independent draws, never whether the axis is called off.
``band_k1`` is the central 90 % interval of ``chi2_N / N`` (N seeds, one draw each): where an honest axis's mean
falls nine times in ten, whatever the band 0.5-2 says (four seeds: 0.18-2.37; twelve: 0.44-1.75).
The tails are one-sided, with no allowance for many axes tested at once (about 30 at 0.05: one or two called
off by chance alone), the axes are not independent (one depth-scale draw moves QR and cameras), and the figures'
tails are heavier than chi-square (one bad seed, e.g. 8.31, moves a mean of eight by one).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

GROUPS = (("QR", ("qr_xyz",)), ("camera position", ("cameras", "position_xyz")),
          ("camera rotation", ("cameras", "rotation_xyz")), ("hand-eye translation", ("hand_eye", "translation_xyz")),
          ("hand-eye rotation", ("hand_eye", "rotation_xyz")))
AXES = "xyz"


def parse_seeds(text: str) -> list[int]:
    """``0-3,6`` -> [0, 1, 2, 3, 6]."""
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out += list(range(int(a), int(b) + 1))
        elif part.strip():
            out.append(int(part))
    return out


def load_points(cache: Path, scenario: str, seeds: list[int]) -> dict[int, dict]:
    """seed -> the accuracy point's JSON (seeds without a file are left out)."""
    out = {}
    for s in seeds:
        f = Path(cache) / "results-accuracy" / f"accuracy-{scenario}-s{s}.json"
        if f.is_file():
            out[s] = json.loads(f.read_text())
    return out


def load_runs(out_dirs: list[Path]) -> dict[str, dict]:
    """name -> ``{"sigma_consistency": ...}`` of each ``posegraph-map run`` output's report.json (posegraph-map's)."""
    out = {}
    for d in out_dirs:
        report = json.loads((Path(d) / "report.json").read_text())
        out[Path(d).name] = {"sigma_consistency": report["accuracy"]["posegraph_map"]["sigma_consistency"]}
    return out


def _get(d: dict, path: tuple[str, ...]):
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def chance(values: list[float], items_per_seed: float | None = None) -> dict:
    """Mean of the per-seed figures, the equivalent independent draws per seed ``k`` from their spread, and the tail
    probabilities of that mean for honest sigmas (``chance`` with that ``k``, ``chance_k1`` with ``k = 1``)."""
    from scipy.stats import chi2

    v = np.asarray(values, float)
    n, m = len(v), float(np.mean(v))
    var = float(np.var(v, ddof=1)) if n > 1 else float("nan")
    k = 2.0 * m**2 / var if np.isfinite(var) and var > 0 else 1.0
    k = float(np.clip(k, 1.0, items_per_seed if items_per_seed else np.inf))

    def tail(kk: float) -> float:
        dof = n * kk
        return float(chi2.cdf(m * dof, dof) if m < 1.0 else chi2.sf(m * dof, dof))

    return {"seeds": n, "mean": m, "k_per_seed": k, "chance": tail(k), "chance_k1": tail(1.0), "band_k1": band(n, 1.0)}


def band(seeds: int, k: float = 1.0, level: float = 0.90) -> tuple[float, float]:
    """Central ``level`` interval of ``chi2_{seeds k} / (seeds k)``: where the mean of ``seeds`` honest per-seed
    figures of ``k`` draws each falls ``level`` of the time (k = 1: four seeds 0.18-2.37, twelve 0.44-1.75)."""
    from scipy.stats import chi2

    dof = seeds * k
    return float(chi2.ppf((1 - level) / 2, dof) / dof), float(chi2.ppf((1 + level) / 2, dof) / dof)


def _items_per_seed(points: dict[int, dict], what: str) -> float | None:
    """The fewest items a seed has (``codes``: the codes posegraph-map found; ``cameras``: the captures), the cap of
    ``k``; None when no point says (a run's report.json): ``k`` is then capped by nothing but the spread."""
    counts = []
    for p in points.values():
        if what == "cameras" and p.get("captures"):
            counts.append(float(p["captures"]))
        elif what == "codes":
            ours = next((r for r in p.get("rows", []) if r.get("method") == "posegraph-map"), None)
            if ours is not None and ours.get("codes_found"):
                counts.append(float(ours["codes_found"]))
    return min(counts) if counts else None


def table(points: dict[int, dict], frame: str) -> list[dict]:
    """One row per group and axis: per-seed values, mean, ``chance``."""
    rows = []
    for label, path in GROUPS:
        for a, axis in enumerate(AXES):
            per = {}
            for s, p in points.items():
                z = _get(p.get("sigma_consistency", {}).get(frame, {}), path)
                if z is not None and z[a] is not None:
                    per[s] = float(z[a])
            if len(per) < 2:
                continue
            items = 1 if label.startswith("hand-eye") else _items_per_seed(points, "codes" if label == "QR" else "cameras")
            rows.append({"group": label, "axis": axis, "per_seed": per, **chance(list(per.values()), items)})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cache", type=Path)
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--seeds", default="0-7")
    ap.add_argument("--split", default=None, help="seeds chosen on (printed apart from the rest of --seeds)")
    ap.add_argument("--frame", default="identifiable", choices=("identifiable", "scale_free", "truth"))
    ap.add_argument("--runs", type=Path, nargs="*", default=[], help="run outputs (report.json) counted as further seeds")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    chosen = parse_seeds(args.split) if args.split else []
    runs = load_runs(args.runs)
    sets = {"all": sorted(set(seeds) | set(chosen))}
    if chosen:
        sets = {"chosen on " + args.split: chosen, "held out " + args.seeds + (" and the runs" if runs else ""): seeds,
                **sets}
    result = {}
    for name, ss in sets.items():
        points = load_points(args.cache, args.scenario, ss)
        if not name.startswith("chosen"):
            points.update(runs)
        if not points:
            print(f"no accuracy points for {args.scenario} seeds {ss} in {args.cache}", file=sys.stderr)
            continue
        rows = table(points, args.frame)
        result[name] = rows
        print(f"\n{args.scenario}, {args.frame} frame, seeds {list(points)} ({name})")
        print(f"{'group':22s} axis  {'per seed':48s} mean   k/seed  chance  chance(k=1)  90 % band (k=1)")
        for r in rows:
            per = " ".join(f"{v:.2f}" for v in r["per_seed"].values())
            flag = "  <-- outside 0.5-2" if not 0.5 <= r["mean"] <= 2.0 else ""
            lo, hi = r["band_k1"]
            print(f"{r['group']:22s} {r['axis']:4s}  {per:48s} {r['mean']:.2f}  {r['k_per_seed']:6.1f}  "
                  f"{r['chance']:.3f}   {r['chance_k1']:.3f}        {lo:.2f}-{hi:.2f}{flag}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
