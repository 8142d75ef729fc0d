"""Checks that every relative link of the documentation resolves inside the repository.

    python3 scripts/check_links.py [FILE.md ...]

Default files: README.md, BENCHMARKS.md, every .md under docs/, and crates/pcam-core/README.md.
A link is a Markdown inline link or image, ``[text](target)`` or ``![alt](target)``, a reference
definition ``[label]: target``, or an HTML ``href="…"`` / ``src="…"``; links inside code spans and
fenced code blocks are not links. For each relative target (no scheme such as ``https:``, no
``mailto:``), the path part (before any ``#anchor``) must name a file or folder that exists and
lies inside the repository; a link to ``#anchor`` alone, or to ``FILE.md#anchor``, must name a
heading of that Markdown file (GitHub's anchor rules: lower case, punctuation dropped, spaces as
hyphens). Absolute paths (``/x``) are refused: they do not resolve on GitHub or in a clone.

Prints one ``FILE:LINE: problem`` line per broken link and exits 1 if there is any; standard
library only.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ["README.md", "BENCHMARKS.md", "docs", "crates/pcam-core/README.md"]

INLINE = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")
HTML = re.compile(r"""(?:href|src)\s*=\s*["']([^"']+)["']""")
SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")
FENCE = re.compile(r"^\s{0,3}(```|~~~)")
CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1")


def markdown_files(args: list[str]) -> list[Path]:
    files = []
    for a in args or DEFAULT:
        p = (ROOT / a) if not os.path.isabs(a) else Path(a)
        if p.is_dir():
            files.extend(sorted(p.rglob("*.md")))
        elif p.exists():
            files.append(p)
        else:
            print(f"{a}: no such file", file=sys.stderr)
            sys.exit(2)
    return files


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading text."""
    text = re.sub(r"`([^`]*)`", r"\1", heading.strip()).lower()
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    in_fence = False
    for line in path.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line):
            in_fence = not in_fence
            continue
        m = re.match(r"^\s{0,3}#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m and not in_fence:
            a = anchor(m.group(1))
            n = seen.get(a, 0)
            seen[a] = n + 1
            out.add(a if n == 0 else f"{a}-{n}")
    return out


def links(path: Path):
    """(line number, target) of every link outside code."""
    in_fence = False
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if FENCE.match(line):
            in_fence = not in_fence
            continue
        if in_fence:
            continue
        text = CODE_SPAN.sub("", line)
        for pattern in (INLINE, HTML):
            for m in pattern.finditer(text):
                yield number, m.group(1)
        m = REFERENCE.match(text)
        if m:
            yield number, m.group(1)


def check(path: Path) -> list[str]:
    problems = []
    where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
    for number, target in links(path):
        if SCHEME.match(target):
            continue  # a URL (https:, mailto:, ...): not a path of the repository
        if target.startswith("/"):
            problems.append(f"{where}:{number}: absolute path {target!r}")
            continue
        part, _, fragment = target.partition("#")
        dest = (path.parent / part).resolve() if part else path.resolve()
        if not dest.is_relative_to(ROOT):
            problems.append(f"{where}:{number}: {target!r} points outside the repository")
            continue
        if not dest.exists():
            problems.append(f"{where}:{number}: {target!r}: no such file")
            continue
        if fragment and dest.suffix == ".md" and dest.is_file():
            if fragment.lower() not in anchors(dest):
                problems.append(f"{where}:{number}: {target!r}: no heading #{fragment}")
    return problems


def main() -> int:
    files = markdown_files(sys.argv[1:])
    problems = [p for f in files for p in check(f)]
    for p in problems:
        print(p)
    print(f"check_links: {len(files)} files, {len(problems)} broken links", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
