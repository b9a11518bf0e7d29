"""Replace one marked section of a markdown file (BENCHMARKS.md), keeping every other section."""

from __future__ import annotations

from pathlib import Path


def replace_section(md: Path, section: str, begin: str, end: str) -> None:
    """Put ``section`` (which starts with ``begin`` and ends with ``end``) where the marked one was, or append it."""
    text = md.read_text() if md.is_file() else "# Benchmarks\n"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + section + rest.split(end, 1)[1]
    else:
        text = text.rstrip() + "\n\n" + section + "\n"
    md.write_text(text)
