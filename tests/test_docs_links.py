"""Every relative link in README.md, CHANGELOG.md and docs/**/*.md points to a file that exists."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# [text](target) and ![alt](target), with an optional "title"; code spans and fenced blocks are
# removed first, so that a bracket inside code is not read as a link.
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.DOTALL | re.MULTILINE)
CODE = re.compile(r"`[^`\n]*`")
EXTERNAL = re.compile(r"^(?:[a-z][a-z0-9+.-]*:|//)", re.IGNORECASE)  # http:, https:, mailto:, ...


def pages():
    found = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return [p for p in found if p.exists()]


def relative_links(text):
    text = CODE.sub("", FENCE.sub("", text))
    for target in LINK.findall(text):
        if EXTERNAL.match(target) or target.startswith("#"):
            continue
        yield target


def test_the_pages_exist():
    names = {p.relative_to(ROOT).as_posix() for p in pages()}
    assert {"README.md", "CHANGELOG.md", "docs/model.md"} <= names


def test_the_link_pattern_reads_links_and_images_but_not_code():
    text = ("[a](x.md#h) ![b](img.png) `[c](no.md)` [d](https://e.org) [e](mailto:a@b) [f](#top)\n"
            "```\n[g](no2.md)\n```\n")
    assert list(relative_links(text)) == ["x.md#h", "img.png"]


@pytest.mark.parametrize("page", pages(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_resolves(page):
    broken = []
    for target in relative_links(page.read_text(encoding="utf-8")):
        path = target.split("#", 1)[0].split("?", 1)[0]
        if not (page.parent / path).resolve().is_file():
            broken.append(target)
    assert not broken, f"{page.relative_to(ROOT)}: links to missing files: {broken}"


def test_the_docs_index_links_every_page_of_docs():
    index = ROOT / "docs" / "index.md"
    linked = {(index.parent / t.split("#", 1)[0]).resolve() for t in relative_links(index.read_text(encoding="utf-8"))}
    pages_of_docs = {p.resolve() for p in (ROOT / "docs").rglob("*.md") if p != index}
    assert pages_of_docs, "docs/ has no pages"
    missing = sorted(str(p.relative_to(ROOT)) for p in pages_of_docs - linked)
    assert not missing, f"docs/index.md does not link {missing}"
    # and the README's "Where next" points to it
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    where_next = readme[readme.index("Where next"):].split("\n\n", 1)[0]
    assert "docs/index.md" in list(relative_links(where_next))
