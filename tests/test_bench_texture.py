"""benchmarks/texture.py: its summary counts and the BENCHMARKS.md section between its own markers only."""

from __future__ import annotations

import argparse

from benchmarks.texture import BEGIN, END, section, summary, write_section


def _row(pair: str, texture: str, before, after, sigma) -> dict:
    return {"session": "large_flat", "pair": pair, "geometry_rank": 3, "rank_after": 6 if texture == "accepted" else 3,
            "texture": texture, "correlation": 0.9, "sigma": sigma, "prior": [30.0, 5.0, 2.0], "before": before,
            "after": after, "colored_icp": [1.0, 2.0, 3.0]}


ROWS = [
    _row("0-1", "accepted", [20.0, -5.0, 3.0], [1.0, -0.5, 0.2], [1.5, 1.5, 2.0]),  # 3 better
    _row("1-2", "accepted", [2.0, 1.0, 0.5], [6.0, 1.2, 0.4], [1.5, None, None]),  # du worse and beyond 3 sigma
    _row("2-3", "refused: correlation 0.12 below 0.5", [9.0, 1.0, 1.0], [9.0, 1.0, 1.0], [None, None, None]),
]


def test_summary_counts_better_worse_and_beyond_three_sigma():
    (line,) = summary(ROWS)
    assert "3 pairs with free directions, texture accepted on 2, refused on 1" in line
    assert "3 better, 1 worse" in line and "1 with the true error beyond 3 claimed sigma" in line


def test_section_is_replaced_between_its_markers_only(tmp_path):
    args = argparse.Namespace(within_noise_mm=1.0, within_noise_deg=0.05)
    text = section(ROWS, [], args)
    assert text.startswith(BEGIN) and text.endswith(END)
    assert "| `large_flat` | 0-1 | 3 -> 6 | 30.0 / 5.0 / 2.0 | 20.0 / -5.0 / 3.0 | 1.0 / -0.5 / 0.2 | 1.5 / 1.5 / 2.0 |" in text
    md = tmp_path / "B.md"
    md.write_text(f"# B\n\n## Other\nkeep me\n\n{BEGIN}\nold\n{END}\n\n## After\nkeep me too\n")
    write_section(md, text)
    out = md.read_text()
    assert "old" not in out and "keep me\n" in out and "keep me too" in out and out.count(BEGIN) == 1
