#!/usr/bin/env python3
"""The layering of each crate under crates/: import circles between files, the longest functions.

    python3 scripts/layers.py [--check] [--max-fn-lines N] [--no-cycles] [--top K] [--crate NAME]...

For each crate, the Rust sources under src/ are read (comments, strings and test code masked:
``#[cfg(test)]`` items, ``#[test]`` functions) and every module path is resolved to the file
that defines the module it names:

* ``use`` trees (``use crate::a::{b, c::d as e};``, ``use super::*;``, ``use self::x;``, and
  2018 uniform paths that start with a child module of the current one);
* paths written in the code (``crate::x::y::f()``, ``super::T``).

A path names the deepest module it reaches (``crate::simd::avx2::exp`` -> ``simd/avx2.rs`` when
that file exists, else ``simd/mod.rs``); inline ``mod name { ... }`` blocks count as part of
their file. That gives one directed graph of files per crate; its strongly connected components
of more than one file are the import circles. The longest non-test ``fn`` bodies (signature line
to closing brace, nested functions counted inside their parent and on their own) are listed
with file:line and their length in lines.

Only reports (exit 0), unless --max-fn-lines N (exit 1 when a non-test function is longer than N
lines) or --no-cycles (exit 1 when a crate has an import circle) is given. --check is the rule
of issue #31 for the crates it names (pcam-core, pcam-cli, pcam-py, pcam-models, unless --crate
says otherwise): --no-cycles --max-fn-lines 120 (a --max-fn-lines given wins). --root DIR reads
DIR/crates/*/src instead of this repository's (scripts/test_layers.py uses it on a fake tree).
Standard library only.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Set, Tuple

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# What --check holds to (issue #31): no import circle and no non-test function over 120 lines in
# these crates.
CHECK_CRATES = ("pcam-core", "pcam-cli", "pcam-py", "pcam-models")
CHECK_MAX_FN_LINES = 120


# --------------------------------------------------------------------------------------------
# masking: comments, strings, char literals, then test code
# --------------------------------------------------------------------------------------------

def _blank(text: str) -> str:
    """Spaces for every character except newlines (line numbers stay)."""
    return re.sub(r"[^\n]", " ", text)


def mask_comments_and_strings(src: str) -> str:
    out: List[str] = []
    i, n = 0, len(src)
    while i < n:
        c = src[i]
        nxt = src[i + 1] if i + 1 < n else ""
        if c == "/" and nxt == "/":
            j = src.find("\n", i)
            j = n if j < 0 else j
            out.append(_blank(src[i:j]))
            i = j
        elif c == "/" and nxt == "*":
            depth, j = 1, i + 2
            while j < n and depth:
                if src.startswith("/*", j):
                    depth, j = depth + 1, j + 2
                elif src.startswith("*/", j):
                    depth, j = depth - 1, j + 2
                else:
                    j += 1
            out.append(_blank(src[i:j]))
            i = j
        elif c in "rb" and re.match(r"(?:br|r)#*\"", src[i:i + 20]) and (i == 0 or not (src[i - 1].isalnum() or src[i - 1] == "_")):
            m = re.match(r"(?:br|r)(#*)\"", src[i:])
            hashes = m.group(1)
            end = src.find('"' + hashes, i + m.end())
            j = n if end < 0 else end + 1 + len(hashes)
            out.append(_blank(src[i:j]))
            i = j
        elif c == '"' or (c == "b" and nxt == '"' and (i == 0 or not (src[i - 1].isalnum() or src[i - 1] == "_"))):
            j = i + (2 if c == "b" else 1)
            while j < n and src[j] != '"':
                j += 2 if src[j] == "\\" else 1
            j = min(n, j + 1)
            out.append('"' + _blank(src[i + 1:j - 1]) + '"' if j - i >= 2 else _blank(src[i:j]))
            i = j
        elif c == "'":
            # a char literal ('x', '\n', '\u{..}', '{') or a lifetime ('a)
            if nxt == "\\":
                j = src.find("'", i + 2)
                j = n if j < 0 else j + 1
                if src[i + 2:i + 3] == "'":      # '\''
                    j = src.find("'", i + 3) + 1 or n
                out.append(_blank(src[i:j]))
                i = j
            elif i + 2 < n and src[i + 2] == "'":
                out.append(_blank(src[i:i + 3]))
                i += 3
            else:
                out.append(c)
                i += 1
        else:
            out.append(c)
            i += 1
    return "".join(out)


def matching_brace(text: str, open_at: int) -> int:
    """Index of the brace closing the one at ``open_at`` (or len(text))."""
    depth = 0
    for j in range(open_at, len(text)):
        ch = text[j]
        if ch == "{":
            depth += 1
        elif ch == "}":
            depth -= 1
            if depth == 0:
                return j
    return len(text)


def item_end(text: str, start: int) -> int:
    """End of the item starting at ``start``: its block's closing brace, or its ``;`` (brackets
    and parentheses skipped, so ``[f32; 3]`` does not end a signature)."""
    depth = 0
    for j in range(start, len(text)):
        ch = text[j]
        if ch in "([":
            depth += 1
        elif ch in ")]":
            depth -= 1
        elif depth == 0 and ch == ";":
            return j
        elif depth == 0 and ch == "{":
            return matching_brace(text, j)
    return len(text)


_TEST_ATTR = re.compile(r"#\[\s*(?:cfg\s*\(\s*(?:all\s*\(\s*)?test\b[^\]]*\)|test)\s*\]")
_ATTR = re.compile(r"\s*#!?\[[^\]]*\]")


def mask_tests(text: str) -> str:
    """Blank ``#[cfg(test)]`` / ``#[test]`` items (and their other attributes)."""
    out = text
    pos = 0
    while True:
        m = _TEST_ATTR.search(out, pos)
        if not m:
            return out
        start = m.start()
        j = m.end()
        while True:   # further attributes of the same item
            a = _ATTR.match(out, j)
            if not a:
                break
            j = a.end()
        end = item_end(out, j)
        out = out[:start] + _blank(out[start:end + 1]) + out[end + 1:]
        pos = end + 1


# --------------------------------------------------------------------------------------------
# modules and paths
# --------------------------------------------------------------------------------------------

@dataclass
class SourceFile:
    path: str                   # relative to the repository root
    module: Tuple[str, ...]     # () for the crate root
    text: str = ""              # masked source
    inline: List[Tuple[int, int, str]] = field(default_factory=list)   # (open, close, name)


def module_of(rel: str) -> Optional[Tuple[str, ...]]:
    """src/lib.rs -> (), src/a.rs -> (a,), src/a/mod.rs -> (a,), src/a/b.rs -> (a, b)."""
    parts = rel[:-3].split("/")
    if parts[-1] in ("lib", "main") and len(parts) == 1:
        return ()
    if parts[-1] == "mod":
        parts = parts[:-1]
    return tuple(parts)


def crate_files(crate_dir: str, root: str = ROOT) -> List[SourceFile]:
    src = os.path.join(crate_dir, "src")
    files = []
    for dirpath, _, names in os.walk(src):
        for name in sorted(names):
            if not name.endswith(".rs"):
                continue
            full = os.path.join(dirpath, name)
            rel_src = os.path.relpath(full, src).replace(os.sep, "/")
            if rel_src.startswith("bin/"):
                continue
            module = module_of(rel_src)
            if module is None:
                continue
            files.append(SourceFile(os.path.relpath(full, root).replace(os.sep, "/"), module))
    return sorted(files, key=lambda f: f.path)


_INLINE_MOD = re.compile(r"\bmod\s+([A-Za-z_]\w*)\s*\{")


@dataclass
class UsePath:
    segs: List[str]             # the path, without a trailing `self` or `*`
    name: Optional[str]         # the name it binds (the alias, else the last segment); None: glob


def expand_use_tree(tree: str) -> List[UsePath]:
    """``a::{b, c::{d, e as f}, self, g::*}`` -> a::b (b), a::c::d (d), a::c::e (f), a (a), a::g (*)."""
    tree = re.sub(r"\s+", " ", tree).strip()
    results: List[UsePath] = []

    def leaf(s: str, prefix: List[str]):
        alias = None
        m = re.match(r"^(.*?)\s+as\s+([A-Za-z_]\w*)$", s)
        if m:
            s, alias = m.group(1), m.group(2)
        segs = [p.strip() for p in s.split("::") if p.strip()]
        glob = bool(segs) and segs[-1] == "*"
        if glob or (segs and segs[-1] == "self"):
            segs = segs[:-1]
        path = prefix + segs
        if not path:
            return
        results.append(UsePath(path, None if glob else (alias or path[-1])))

    def walk(s: str, prefix: List[str]):
        s = s.strip()
        brace = s.find("{")
        if brace < 0:
            if s:
                leaf(s, prefix)
            return
        head = [p.strip() for p in s[:brace].split("::") if p.strip()]
        inner = s[brace + 1:s.rfind("}")]
        depth, last, parts = 0, 0, []
        for k, ch in enumerate(inner):
            if ch == "{":
                depth += 1
            elif ch == "}":
                depth -= 1
            elif ch == "," and depth == 0:
                parts.append(inner[last:k])
                last = k + 1
        parts.append(inner[last:])
        for part in parts:
            walk(part, prefix + head)

    walk(tree, [])
    return results


_DEFINES = r"\b(?:fn|struct|enum|union|trait|type|const|static|mod|macro_rules!)\s+{}\b"


_USE = re.compile(r"\buse\s+([^;]+);")
_PATH = re.compile(r"(?<![\w:])(?:crate|super|self)(?:\s*::\s*(?:[A-Za-z_]\w*|\*))+")


class Crate:
    def __init__(self, name: str, files: List[SourceFile], root: str = ROOT):
        self.name = name
        self.files = files
        self.root = root
        self.by_module: Dict[Tuple[str, ...], SourceFile] = {}
        for f in files:
            # a crate with lib.rs and main.rs: the library is the root of `crate::` paths
            if f.module == () and f.path.endswith("main.rs") and () in self.by_module:
                continue
            self.by_module.setdefault(f.module, f)
        self.inline_modules: Dict[Tuple[str, ...], SourceFile] = {}
        self.edges: Dict[str, Dict[str, int]] = {f.path: {} for f in files}
        # the names each module's `use` declarations bind, and its glob imports
        self.bindings: Dict[Tuple[str, ...], Dict[str, List[str]]] = {}
        self.globs: Dict[Tuple[str, ...], List[List[str]]] = {}
        self.uses: List[Tuple[SourceFile, Tuple[str, ...], int, List[UsePath]]] = []

    def load(self):
        for f in self.files:
            with open(os.path.join(self.root, f.path), encoding="utf-8") as fh:
                raw = fh.read()
            f.text = mask_tests(mask_comments_and_strings(raw))
            for m in _INLINE_MOD.finditer(f.text):
                close = matching_brace(f.text, m.end() - 1)
                f.inline.append((m.end() - 1, close, m.group(1)))
        for f in self.files:
            for open_at, _, name in f.inline:
                path = self.scope_at(f, open_at + 1)
                self.inline_modules.setdefault(path, f)
        for f in self.files:
            for m in _USE.finditer(f.text):
                scope = self.scope_at(f, m.start())
                paths = expand_use_tree(m.group(1))
                self.uses.append((f, scope, m.start(), paths))
                for u in paths:
                    if u.name is None:
                        self.globs.setdefault(scope, []).append(u.segs)
                    elif u.name != "_":
                        self.bindings.setdefault(scope, {})[u.name] = u.segs

    def scope_at(self, f: SourceFile, pos: int) -> Tuple[str, ...]:
        """The module at ``pos`` of ``f``: its file's module plus the inline modules around it."""
        scope = list(f.module)
        for open_at, close, name in sorted(f.inline):
            if open_at < pos <= close:
                scope.append(name)
        return tuple(scope)

    def module_file(self, module: Tuple[str, ...]) -> Optional[SourceFile]:
        return self.by_module.get(module) or self.inline_modules.get(module)

    def resolve(self, scope: Tuple[str, ...], segs: Sequence[str], depth: int = 0) -> Optional[SourceFile]:
        """The file that defines what ``segs`` names from ``scope``: the deepest module the path
        reaches, or, where it goes on to an item that module only imports (`pub use a::X`, a
        glob), the file that item comes from; None for other crates and std."""
        segs = [s for s in segs if s]
        if not segs or depth > 16:
            return None
        if segs[0] == "crate":
            current: Tuple[str, ...] = ()
            rest = segs[1:]
        elif segs[0] in ("super", "self"):
            current = scope
            rest = list(segs)
            while rest and rest[0] in ("super", "self"):
                if rest[0] == "super":
                    if not current:
                        return None
                    current = current[:-1]
                rest = rest[1:]
        elif self.module_file(scope + (segs[0],)) is not None:
            current, rest = scope, list(segs)       # a 2018 uniform path into a child module
        else:
            return None                             # another crate, std, or an item in scope
        for seg in rest:
            if self.module_file(current + (seg,)) is not None:
                current = current + (seg,)
                continue
            found, target = self.follow(current, seg, depth)
            if found:
                return target
            break
        return self.module_file(current)

    def follow(self, module: Tuple[str, ...], name: str, depth: int) -> Tuple[bool, Optional[SourceFile]]:
        """Where ``module``'s ``name`` comes from, if the module imports it: (True, its file, or
        None for another crate); (False, None) when the module defines it (or nothing says)."""
        bound = self.bindings.get(module, {}).get(name)
        if bound is not None:
            return True, self.resolve(module, bound, depth + 1)
        pattern = re.compile(_DEFINES.format(re.escape(name)))
        for glob in self.globs.get(module, []):
            target = self.resolve(module, glob + [name], depth + 1)
            if target is None:
                continue
            if pattern.search(target.text) or name in self.bindings.get(self.module_path(target), {}):
                return True, target
        return False, None

    def module_path(self, f: SourceFile) -> Tuple[str, ...]:
        return f.module

    def add_edge(self, f: SourceFile, target: Optional[SourceFile], pos: int):
        if target is None or target.path == f.path:
            return
        line = f.text.count("\n", 0, pos) + 1
        self.edges[f.path].setdefault(target.path, line)

    def build_graph(self):
        for f, scope, pos, paths in self.uses:
            for u in paths:
                self.add_edge(f, self.resolve(scope, u.segs), pos)
        for f in self.files:
            text = f.text
            used = []
            for m in _USE.finditer(text):
                used.append((m.start(), m.end()))
            masked = list(text)
            for a, b in used:
                masked[a:b] = _blank(text[a:b])
            rest = "".join(masked)
            for m in _PATH.finditer(rest):
                segs = [s.strip() for s in m.group(0).split("::")]
                self.add_edge(f, self.resolve(self.scope_at(f, m.start()), segs), m.start())

    def cycles(self) -> List[List[str]]:
        """Strongly connected components with more than one file (Tarjan, iterative)."""
        index: Dict[str, int] = {}
        low: Dict[str, int] = {}
        on_stack: Set[str] = set()
        stack: List[str] = []
        out: List[List[str]] = []
        counter = 0
        for root in sorted(self.edges):
            if root in index:
                continue
            work = [(root, iter(sorted(self.edges[root])))]
            index[root] = low[root] = counter
            counter += 1
            stack.append(root)
            on_stack.add(root)
            while work:
                node, children = work[-1]
                advanced = False
                for child in children:
                    if child not in index:
                        index[child] = low[child] = counter
                        counter += 1
                        stack.append(child)
                        on_stack.add(child)
                        work.append((child, iter(sorted(self.edges[child]))))
                        advanced = True
                        break
                    if child in on_stack:
                        low[node] = min(low[node], index[child])
                if advanced:
                    continue
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
        return sorted(out, key=lambda c: (-len(c), c))

    def functions(self) -> List[Tuple[int, str, int, str]]:
        """(length in lines, file, line, name) of every non-test fn with a body."""
        found = []
        for f in self.files:
            text = f.text
            for m in re.finditer(r"\bfn\s+([A-Za-z_]\w*)", text):
                end = item_end(text, m.end())
                if end >= len(text) or text[end] != "}":
                    continue   # a declaration without a body
                first = text.count("\n", 0, m.start()) + 1
                last = text.count("\n", 0, end) + 1
                found.append((last - first + 1, f.path, first, m.group(1)))
        return found


def crate_name(crate_dir: str) -> str:
    cargo = os.path.join(crate_dir, "Cargo.toml")
    try:
        with open(cargo, encoding="utf-8") as fh:
            m = re.search(r'^\s*name\s*=\s*"([^"]+)"', fh.read(), re.M)
            if m:
                return m.group(1)
    except OSError:
        pass
    return os.path.basename(crate_dir)


def short(path: str, crate_dir: str, root: str = ROOT) -> str:
    prefix = os.path.relpath(os.path.join(crate_dir, "src"), root).replace(os.sep, "/") + "/"
    return path[len(prefix):] if path.startswith(prefix) else path


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--max-fn-lines", type=int, default=None,
                    help="exit 1 when a non-test function is longer than this many lines")
    ap.add_argument("--no-cycles", action="store_true", help="exit 1 when a crate has an import circle")
    ap.add_argument("--top", type=int, default=15, help="how many of the longest functions to list per crate")
    ap.add_argument("--crate", action="append", default=None,
                    help="only this crate (its folder name under crates/ or its package name; repeatable)")
    ap.add_argument("--check", action="store_true",
                    help=f"exit 1 on an import circle or a non-test function over {CHECK_MAX_FN_LINES} "
                         f"lines in {', '.join(CHECK_CRATES)}")
    ap.add_argument("--root", default=ROOT, help="the repository whose crates/ are read (default: this one)")
    args = ap.parse_args(argv)
    if args.check:
        args.no_cycles = True
        if args.max_fn_lines is None:
            args.max_fn_lines = CHECK_MAX_FN_LINES
        if args.crate is None:
            args.crate = list(CHECK_CRATES)
    root = os.path.abspath(args.root)

    crates_dir = os.path.join(root, "crates")
    dirs = sorted(os.path.join(crates_dir, d) for d in os.listdir(crates_dir)
                  if os.path.isdir(os.path.join(crates_dir, d, "src")))
    total_cycles = 0
    too_long: List[Tuple[int, str, int, str]] = []
    unmatched = set(args.crate or ())
    for crate_dir in dirs:
        name = crate_name(crate_dir)
        if args.crate and name not in args.crate and os.path.basename(crate_dir) not in args.crate:
            continue
        unmatched -= {name, os.path.basename(crate_dir)}
        crate = Crate(name, crate_files(crate_dir, root), root)
        crate.load()
        crate.build_graph()
        n_edges = sum(len(v) for v in crate.edges.values())
        cycles = crate.cycles()
        total_cycles += len(cycles)
        print(f"== {name}: {len(crate.files)} files, {n_edges} imports between files, "
              f"{len(cycles)} import circle(s) ==")
        for k, comp in enumerate(cycles, 1):
            members = set(comp)
            print(f"  circle {k} ({len(comp)} files): " + ", ".join(short(p, crate_dir, root) for p in comp))
            for p in comp:
                inside = [(t, line) for t, line in sorted(crate.edges[p].items()) if t in members]
                print(f"      {short(p, crate_dir, root)} -> "
                      + ", ".join(f"{short(t, crate_dir, root)} (line {line})" for t, line in inside))
        funcs = sorted(crate.functions(), key=lambda x: (-x[0], x[1], x[2]))
        print(f"  longest non-test functions (of {len(funcs)}):")
        for length, path, line, fn in funcs[:args.top]:
            print(f"    {length:5d} lines  {path}:{line}  {fn}")
        if args.max_fn_lines is not None:
            too_long += [f for f in funcs if f[0] > args.max_fn_lines]

    status = 0
    if unmatched:
        # a crate renamed or moved would otherwise pass unread
        print(f"error: no crate named {', '.join(sorted(unmatched))} under {crates_dir}", file=sys.stderr)
        status = 1
    if args.no_cycles and total_cycles:
        print(f"error: {total_cycles} import circle(s) (--no-cycles)", file=sys.stderr)
        status = 1
    if args.max_fn_lines is not None and too_long:
        print(f"error: {len(too_long)} non-test function(s) longer than {args.max_fn_lines} lines "
              f"(--max-fn-lines):", file=sys.stderr)
        for length, path, line, fn in sorted(too_long, key=lambda x: -x[0]):
            print(f"    {length:5d} lines  {path}:{line}  {fn}", file=sys.stderr)
        status = 1
    return status


if __name__ == "__main__":
    sys.exit(main())
