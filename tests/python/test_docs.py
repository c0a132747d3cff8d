"""The repository carries its own design: every cited doc section exists, and nothing
points outside the repository."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# `docs/design.md §3.4`, or `design.md §6` from inside docs/; a range `§3.4–3.5`.
CITE = re.compile(
    r"((?:docs/)?[\w-]+\.md)`?\s+§(\d+(?:\.\d+)?[a-z]?)(?:[–-](\d+(?:\.\d+)?[a-z]?))?"
)
HEADING = re.compile(r"^#{1,6}\s+(\d+(?:\.\d+)?[a-z]?)\.?\s", re.MULTILINE)
# The starting contract lived beside the checkout; spelled apart so this file passes itself.
OUTSIDE = re.compile(
    r"\.\./" + "shared" + r"|\b" + "shared" + r"/|\b(DESIGN|FACTS|ECOSYSTEM|STYLE)\.md\b"
)
TEXT = (".py", ".pyi", ".rs", ".md", ".toml", ".urdf", ".xml", ".txt", ".cfg", "Makefile", ".sh")


def tracked_text_files() -> list:
    out = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    return [ROOT / f for f in out.split() if f.endswith(TEXT) and (ROOT / f).is_file()]


def resolve(citing: Path, name: str) -> Path:
    if name.startswith("docs/"):
        return ROOT / name
    # A bare `x.md` from inside docs/ is a sibling; from elsewhere it is under docs/.
    return (citing.parent if citing.parent.name == "docs" else ROOT / "docs") / name


def sections(path: Path) -> set:
    return set(HEADING.findall(path.read_text()))


def test_every_cited_doc_section_exists():
    missing, seen = [], 0
    cache: dict = {}
    for f in tracked_text_files():
        for m in CITE.finditer(f.read_text(errors="replace")):
            doc = resolve(f, m.group(1))
            seen += 1
            where = f"{f.relative_to(ROOT)}: {m.group(0)}"
            if not doc.is_file():
                missing.append(f"{where} (no file {doc.relative_to(ROOT)})")
                continue
            have = cache.setdefault(doc, sections(doc))
            for sec in filter(None, (m.group(2), m.group(3))):
                if sec not in have:
                    missing.append(f"{where} (no section {sec} in {doc.relative_to(ROOT)})")
    assert seen > 50, f"only {seen} citations found: is the pattern still right?"
    assert not missing, "cited doc sections that do not exist:\n" + "\n".join(missing)


def test_nothing_refers_outside_the_repository():
    bad = []
    for f in tracked_text_files():
        for i, line in enumerate(f.read_text(errors="replace").splitlines(), 1):
            if OUTSIDE.search(line):
                bad.append(f"{f.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not bad, "references to documents outside the repository:\n" + "\n".join(bad)


def test_the_design_has_its_numbered_sections():
    have = sections(ROOT / "docs" / "design.md")
    for sec in [
        "1",
        "2",
        "3",
        "3.1",
        "3.2",
        "3.3",
        "3.4",
        "3.5",
        "3.5b",
        "3.6",
        "4",
        "5",
        "6",
        "7",
    ]:
        assert sec in have, f"docs/design.md lacks section {sec}"
