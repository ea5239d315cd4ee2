"""The README's table of reasons an input is skipped is the code's list, reason for reason."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from utm_predict.rejects import REASONS, Rejects

README = Path(__file__).resolve().parents[1] / "README.md"


def _readme_table() -> dict[str, tuple[str, ...]]:
    text = README.read_text()
    start = text.index("### Every reason an input is skipped")
    following = text.find("\n## ", start)
    section = text[start:following if following >= 0 else len(text)]
    rows = re.findall(r"^\| (?!stage|---)(.+?) \| (.+?) \|$", section, flags=re.MULTILINE)
    return {stage: tuple(re.findall(r"`([^`]+)`", _strip_notes(reasons)))
            for stage, reasons in rows}


def _strip_notes(cell: str) -> str:
    """The reasons of a cell without the parenthesised notes between them."""
    return re.sub(r"\([^()]*\)", "", cell)


def test_the_readme_lists_every_reason_the_code_counts_by_stage() -> None:
    assert _readme_table() == REASONS


def test_a_reason_nobody_listed_is_refused() -> None:
    with pytest.raises(ValueError, match="not listed"):
        Rejects().add("something new")
