"""Every document the code and docs point a reader to is in the repository: Markdown links and `*.md`
names in README.md, docs/, the sources, tests, benchmarks and examples resolve to files a fresh clone has."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOTS = ("README.md", "docs", "ltdata", "cli", "tests", "benchmarks", "examples", "scripts", "pipelines")
SUFFIXES = {".md", ".py", ".toml", ".sh", ".ipynb", ".html", ".js", ".txt"}
MD_NAME = re.compile(r"(?<![\w./-])((?:\.\.?/)?[\w./-]*[\w-]+\.md)\b")  # docs/sync.md, ../README.md
MD_LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")  # [text](path#anchor)


def _texts() -> list[Path]:
    files = []
    for root in ROOTS:
        path = REPO / root
        found = [path] if path.is_file() else sorted(path.rglob("*"))
        files += [p for p in found if p.is_file() and p.suffix in SUFFIXES and "__pycache__" not in p.parts]
    return files


def _resolves(name: str, where: Path) -> bool:
    """`name` as written in `where`: relative to that file's folder, the repository root or docs/ (code joins
    `REPO / "docs" / NAME` from parts)."""
    return any((base / name).resolve().is_file() and (base / name).resolve().is_relative_to(REPO)
               for base in (where.parent, REPO, REPO / "docs"))


def test_every_named_markdown_file_is_in_the_repository():
    missing = []
    for path in _texts():
        for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            for name in MD_NAME.findall(line):
                if not _resolves(name, path):
                    missing.append(f"{path.relative_to(REPO)}:{lineno}: {name}")
    assert not missing, "documents a fresh clone does not have:\n" + "\n".join(missing)


def test_every_relative_link_in_the_docs_resolves():
    broken = []
    for path in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            for target in MD_LINK.findall(line):
                if "://" in target or target.startswith("mailto:"):
                    continue
                if not (path.parent / target).resolve().exists():
                    broken.append(f"{path.relative_to(REPO)}:{lineno}: {target}")
    assert not broken, "broken links:\n" + "\n".join(broken)
