"""Tests of scripts/layers.py on tiny fake crates (python3 -m unittest discover -s scripts).

Each test writes a crates/<name>/src tree in a temporary folder and runs layers.py's main on it
with --root, as scripts/test.sh's layers stage runs it on the repository.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile
import textwrap
import unittest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import layers  # noqa: E402


def long_fn(name: str, lines: int) -> str:
    """A function of exactly ``lines`` lines, signature to closing brace."""
    body = "".join(f"    let _x{k} = {k};\n" for k in range(lines - 2))
    return f"fn {name}() {{\n{body}}}\n"


class FakeTree:
    def __init__(self, crates: dict):
        self.dir = tempfile.TemporaryDirectory()
        for crate, files in crates.items():
            src = os.path.join(self.dir.name, "crates", crate, "src")
            for rel, text in files.items():
                path = os.path.join(src, rel)
                os.makedirs(os.path.dirname(path), exist_ok=True)
                with open(path, "w", encoding="utf-8") as fh:
                    fh.write(textwrap.dedent(text))
            with open(os.path.join(self.dir.name, "crates", crate, "Cargo.toml"), "w") as fh:
                fh.write(f'[package]\nname = "{crate}"\n')

    def run(self, *args: str):
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            status = layers.main(["--root", self.dir.name, *args])
        return status, out.getvalue(), err.getvalue()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.dir.cleanup()


LIB = """
pub mod a;
pub mod b;
"""


class LayersCheck(unittest.TestCase):
    def test_a_circle_between_two_files_fails_the_check(self):
        tree = {"pcam-core": {
            "lib.rs": LIB,
            "a.rs": "use crate::b::helper;\npub fn top() { helper() }\n",
            "b.rs": "pub fn helper() { super::a::top() }\n",
        }}
        with FakeTree(tree) as t:
            status, out, err = t.run("--check", "--crate", "pcam-core")
        self.assertEqual(status, 1, out + err)
        self.assertIn("circle 1 (2 files): a.rs, b.rs", out)
        self.assertIn("a.rs -> b.rs (line 1)", out)
        self.assertIn("1 import circle(s)", err)

    def test_imports_pointing_down_pass(self):
        tree = {"pcam-core": {
            "lib.rs": LIB,
            "a.rs": "use crate::b::helper;\npub fn top() { helper() }\n",
            "b.rs": "pub fn helper() {}\n",
        }}
        with FakeTree(tree) as t:
            status, out, err = t.run("--check", "--crate", "pcam-core")
        self.assertEqual(status, 0, out + err)
        self.assertIn("0 import circle(s)", out)

    def test_a_circle_is_only_reported_without_check(self):
        tree = {"pcam-core": {
            "lib.rs": LIB,
            "a.rs": "pub fn top() { crate::b::helper() }\n",
            "b.rs": "pub fn helper() { crate::a::top() }\n",
        }}
        with FakeTree(tree) as t:
            status, out, _ = t.run()
        self.assertEqual(status, 0)
        self.assertIn("1 import circle(s)", out)

    def test_a_circle_in_test_code_does_not_count(self):
        tree = {"pcam-core": {
            "lib.rs": LIB,
            "a.rs": "use crate::b::helper;\npub fn top() { helper() }\n",
            "b.rs": "pub fn helper() {}\n#[cfg(test)]\nmod tests {\n    use crate::a::top;\n}\n",
        }}
        with FakeTree(tree) as t:
            status, out, err = t.run("--check", "--crate", "pcam-core")
        self.assertEqual(status, 0, out + err)

    def test_a_function_over_120_lines_fails_and_a_test_function_does_not(self):
        tree = {"pcam-core": {
            "lib.rs": long_fn("fits", 120) + "#[test]\n" + long_fn("long_test", 300),
        }}
        with FakeTree(tree) as t:
            self.assertEqual(t.run("--check", "--crate", "pcam-core")[0], 0)
        tree["pcam-core"]["lib.rs"] += long_fn("too_long", 121)
        with FakeTree(tree) as t:
            status, _, err = t.run("--check", "--crate", "pcam-core")
        self.assertEqual(status, 1)
        self.assertIn("121 lines  crates/pcam-core/src/lib.rs:", err)
        self.assertIn("too_long", err)
        self.assertNotIn("long_test", err)

    def test_check_reads_the_four_crates_and_fails_when_one_is_missing(self):
        tree = {name: {"lib.rs": "pub fn f() {}\n"} for name in layers.CHECK_CRATES}
        tree["pcam-pairs"] = {"lib.rs": long_fn("not_checked", 200)}
        with FakeTree(tree) as t:
            status, out, err = t.run("--check")
            self.assertEqual(status, 0, out + err)
            self.assertNotIn("pcam-pairs", out)
        del tree["pcam-py"]
        with FakeTree(tree) as t:
            status, _, err = t.run("--check")
        self.assertEqual(status, 1)
        self.assertIn("no crate named pcam-py", err)


if __name__ == "__main__":
    unittest.main()
