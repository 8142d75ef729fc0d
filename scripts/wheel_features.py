#!/usr/bin/env python3
"""Checks that the wheel build resolves the shared dependencies' features as the test build does.

    python3 scripts/wheel_features.py [--wheel-features F] [--test-features G]

Cargo resolves features per build: `cargo test --workspace` (scripts/test.sh's rust stage) turns
on, through the members' dev-dependencies and pcam-cli, features that `maturin build` (which
builds `-p pcam-py` alone) would not, and then every crate above a differing one is compiled a
second time for the wheel (about 40 of them: faer, gemm, nalgebra, ...). crates/pcam-py/Cargo.toml
names those features, so that the wheel reuses the test build's artifacts. This script compares
the two resolutions (`cargo tree`: pcam-py with `pyo3/extension-module` and F as maturin builds
it, the workspace with G as cargo test gets them; scripts/test.sh's onnx stage checks its onnx
wheel so) and exits 1, listing what to add there, when a package other than PyO3's own differs.
Standard library only.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from typing import Dict, List, Set

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The wheel builds PyO3 with extension-module (no libpython link) and the tests without: these
# are compiled twice on purpose.
WHEEL_ONLY = ("pyo3", "pyo3-ffi", "pyo3-build-config", "pyo3-macros", "pyo3-macros-backend")


def resolved_features(args: List[str]) -> Dict[str, Set[str]]:
    """package (name and version) -> the features one `cargo tree` resolution turns on."""
    out = subprocess.run(
        ["cargo", "tree", "--quiet", "--prefix", "none", "-f", "{p}|{f}", *args],
        cwd=ROOT, check=True, capture_output=True, text=True,
    ).stdout
    features: Dict[str, Set[str]] = {}
    for line in out.splitlines():
        line = line.replace(" (*)", "").strip()
        if "|" not in line:
            continue
        package, names = line.split("|", 1)
        package = " ".join(package.split()[:2])   # name and version, not the path
        features.setdefault(package, set()).update(n for n in names.split(",") if n)
    return features


def differences(workspace: Dict[str, Set[str]], wheel: Dict[str, Set[str]]) -> List[str]:
    lines = []
    for package in sorted(wheel):
        if package.split()[0] in WHEEL_ONLY or package not in workspace:
            continue
        only_tests = sorted(workspace[package] - wheel[package])
        only_wheel = sorted(wheel[package] - workspace[package])
        if only_tests or only_wheel:
            lines.append(f"  {package}: the test build only {only_tests}, the wheel only {only_wheel}")
    return lines


def main(argv: List[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--wheel-features", default="", help="maturin's --features (e.g. onnx)")
    ap.add_argument("--test-features", default="", help="cargo test --workspace's --features")
    args = ap.parse_args(argv)
    wheel_features = ",".join(f for f in ["pyo3/extension-module", args.wheel_features] if f)
    test_features = ["--features", args.test_features] if args.test_features else []
    workspace = resolved_features(["--workspace", "-e", "normal,build,dev", *test_features])
    wheel = resolved_features(["-p", "pcam-py", "-e", "normal,build", "--features", wheel_features])
    found = differences(workspace, wheel)
    if found:
        print("error: the wheel build resolves these dependencies' features differently from "
              "cargo test --workspace, so it compiles them and everything above them again; "
              "add the test build's features to crates/pcam-py/Cargo.toml:", file=sys.stderr)
        print("\n".join(found), file=sys.stderr)
        return 1
    print(f"wheel features: the same as the test build's for {len(wheel)} packages "
          f"(PyO3's own aside)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
