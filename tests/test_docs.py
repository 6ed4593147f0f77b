"""The docs stay true to the code."""

from __future__ import annotations

from pathlib import Path

from tem_continual.protocol import keys_markdown

ROOT = Path(__file__).resolve().parents[1]


def test_protocols_doc_lists_every_key_as_the_code_defines_it() -> None:
    doc = (ROOT / "docs" / "protocols.md").read_text()
    assert keys_markdown() in doc, "regenerate the table with: python -m tem_continual.protocol"
