"""The docs' references into this repository resolve: every `path:line` of docs/fidelity.md and docs/architecture.md names
a file that exists and lines it has, so a moved or shortened file fails here instead of misleading a reader."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REF = re.compile(r"`((?:mgwarp|kernels|tasks|cli|configs|bench|tests|examples)/[\w/.]+\.(?:py|yaml|sh))(?::([\d,\- ]+))?`")


def references(doc: str):
    text = (ROOT / doc).read_text()
    for m in REF.finditer(text):
        yield text.count("\n", 0, m.start()) + 1, m.group(1), [int(x) for x in re.findall(r"\d+", m.group(2) or "")]


@pytest.mark.parametrize("doc", ["docs/fidelity.md", "docs/architecture.md"])
def test_doc_references_resolve(doc):
    bad, seen = [], 0
    for at, path, lines in references(doc):
        seen += 1
        f = ROOT / path
        if not f.is_file():
            bad.append(f"{doc}:{at}: {path} does not exist")
            continue
        n = len(f.read_text().splitlines())
        bad += [f"{doc}:{at}: {path}:{x} is past its last line ({n})" for x in lines if x > n]
    if doc == "docs/fidelity.md":  # the table cites file:line throughout; none found means the pattern no longer matches
        assert seen, f"{doc}: no references found (has the citation format changed?)"
    assert not bad, "\n".join(bad)
