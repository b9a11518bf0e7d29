"""benchmarks.sigma_seeds: the chance of a mean (err/sigma)^2 over seeds, from seeded draws."""

from __future__ import annotations

import json

import numpy as np

from benchmarks.sigma_seeds import band, chance, load_points, main, parse_seeds, table


def _seed_figures(rng, seeds: int, items: int, sigma_ratio: float, common: float) -> list[float]:
    """Per-seed mean (e / sigma_reported)^2 over ``items`` errors that share one common draw per seed (weight
    ``common`` of the variance); the reported sigma is ``sigma_ratio`` times the true one."""
    out = []
    for _ in range(seeds):
        e = np.sqrt(common) * rng.normal() + np.sqrt(1 - common) * rng.normal(size=items)
        out.append(float(np.mean((e / sigma_ratio) ** 2)))
    return out


def test_honest_sigmas_are_rarely_called_off_and_twice_too_large_ones_are():
    rng = np.random.default_rng(5)
    def off(c: dict) -> bool:  # the criterion the module states: both tails below 0.05
        return c["chance"] < 0.05 and c["chance_k1"] < 0.05

    honest = [chance(_seed_figures(rng, 8, 25, 1.0, 0.3), 25) for _ in range(300)]
    wide = [chance(_seed_figures(rng, 8, 25, 2.0, 0.3), 25) for _ in range(300)]
    # k from the spread alone is optimistic (about 3x the nominal rate of false calls at 0.05 with eight seeds) ...
    assert 0.05 < np.mean([c["chance"] < 0.05 for c in honest]) < 0.25
    assert np.mean([off(c) for c in honest]) < 0.05  # ... with k = 1 as well, an honest axis is rarely called off
    assert np.mean([off(c) for c in wide]) > 0.6  # sigma 2x too large: a mean near 0.25 over 8 seeds
    # with one draw per seed (the hand-eye) four seeds at 0.1 are a 2 % event, eight seeds at 0.8 are not
    assert abs(chance([0.1] * 4, 1)["chance"] - 0.0175) < 0.001
    assert chance([0.05, 0.15, 0.07, 0.16, 0.0, 0.59, 5.39, 0.10], 1)["chance"] > 0.3


def test_reads_the_benchmarks_points_per_seed(tmp_path):
    (tmp_path / "results-accuracy").mkdir()
    for s, v in ((0, 0.2), (1, 0.4), (2, None)):
        sc = {"identifiable": {"qr_xyz": [v, 1.0, 1.0], "hand_eye": {"translation_xyz": [None, 0.5, 0.5],
                                                                     "rotation_xyz": [1.0, 1.0, 1.0]}}}
        (tmp_path / "results-accuracy" / f"accuracy-paper-s{s}.json").write_text(json.dumps({"sigma_consistency": sc}))
    assert parse_seeds("0-2,5") == [0, 1, 2, 5]
    points = load_points(tmp_path, "paper", [0, 1, 2, 5])
    assert sorted(points) == [0, 1, 2]
    rows = {(r["group"], r["axis"]): r for r in table(points, "identifiable")}
    assert rows[("QR", "x")]["per_seed"] == {0: 0.2, 1: 0.4}  # a held (None) axis is left out, not counted as 0
    assert abs(rows[("QR", "x")]["mean"] - 0.3) < 1e-12
    assert ("hand-eye translation", "x") not in rows
    assert main([str(tmp_path), "--seeds", "1-2", "--split", "0"]) == 0


def test_k_per_seed_is_capped_by_the_codes_and_cameras_a_seed_has(tmp_path):
    """Review item 6: the docstring caps k at the items per seed; QR and cameras were uncapped (items None)."""
    (tmp_path / "results-accuracy").mkdir()
    for s, v in ((0, 1.0), (1, 1.001), (2, 0.999)):  # nearly no spread: k from it alone is ~1e6
        sc = {"identifiable": {"qr_xyz": [v, v, v], "cameras": {"position_xyz": [v, v, v], "rotation_xyz": [v, v, v]}}}
        rows = [{"method": "posegraph-map", "codes_found": 9 + s}, {"method": "paper method", "codes_found": 2}]
        (tmp_path / "results-accuracy" / f"accuracy-paper-s{s}.json").write_text(
            json.dumps({"sigma_consistency": sc, "captures": 20 + s, "rows": rows}))
    rows = {(r["group"], r["axis"]): r for r in table(load_points(tmp_path, "paper", [0, 1, 2]), "identifiable")}
    assert rows[("QR", "x")]["k_per_seed"] == 9.0  # the fewest codes posegraph-map found on a seed
    assert rows[("camera position", "y")]["k_per_seed"] == 20.0  # the fewest captures
    # the verdict (both tails below 0.05) is chance_k1's: where it is below 0.05, chance (k >= 1) is below it too
    rng = np.random.default_rng(6)
    for _ in range(200):
        c = chance(list(rng.choice([0.2, 0.4, 3.0, 5.0]) * rng.uniform(0.5, 1.5, 8)), 25)
        if c["chance_k1"] < 0.05:
            assert c["chance"] <= c["chance_k1"]


def test_the_band_holds_nine_in_ten_honest_means_of_one_draw_per_seed():
    lo, hi = band(4)
    assert (round(lo, 2), round(hi, 2)) == (0.18, 2.37)
    assert band(12)[0] > lo and band(12)[1] < hi  # more seeds, a narrower band
    rng = np.random.default_rng(7)
    means = np.mean(rng.chisquare(1, size=(4000, 4)), axis=1)
    inside = np.mean((means >= lo) & (means <= hi))
    assert abs(inside - 0.90) < 0.02
    assert chance([0.1] * 4, 1)["band_k1"] == band(4)
