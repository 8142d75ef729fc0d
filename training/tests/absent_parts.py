"""Parts a machine may lack, and what a test does without one (used by training/tests and, loaded
by path, by crates/pcam-py/tests: one definition for both suites).

A test that cannot run because a part is absent calls ``absent(part, why)``: a skip on a
developer's machine, a failure when ``CI`` is set (to anything but "", "0", "false", "no")
unless ``PCAM_ABSENT`` (names separated by commas or spaces) says that part is absent on
purpose.  So a CI run means the same on every machine: whatever it skips, it says it skips.
In CI, any other skip (one that does not go through ``absent``) fails too (the two report hooks
below, which each suite's conftest.py installs).  The parts:

  shared-data  ../shared/data beside the checkout (the bunny, the meshes, the real scans)
  onnx         the onnx and onnxruntime packages (training) / an onnx wheel, its graphs and
               ONNX Runtime (crates/pcam-py: scripts/test.sh runs those in a second pass)
  open3d       the open3d package (the scan simulator; not in training/requirements.txt)
  pcam-bin     the Rust command, target/release/pcam (cargo build --release -p pcam-cli)
  ray          Ray (pcam[ray])
  bf16         a CPU with AVX512-BF16 and AVX-512 (pcam's bf16 kernels; AMX too where present)
  avx512       a CPU with AVX-512F, pcam's kernels not capped below it (PCAM_SIMD, PCAM_NO_SIMD)
  amx          a CPU with AMX-BF16 and AMX-TILE (and AVX512-BF16, AVX512BW), PCAM_NO_AMX unset
  posix        named pipes and signals
  cpu-only     a machine without a CUDA GPU (the "no CUDA device" error path)

The Rust tests use the same names and rule through ``pcam_core::absent::absent(part, why)``
(crates/pcam-core/src/absent.rs).

.ci/run names the parts it finds absent (avx512, bf16 and amx from the CPU flags in /proc/cpuinfo
and the SIMD caps in the environment, cpu-only where a GPU is present, shared-data where
../shared/data is missing, open3d, which CI does not install) and prints them; scripts/test.sh
adds the ones a stage lacks on purpose (the onnx wheel before its own pass).
PCAM_ONNX_REQUIRED=1 and PCAM_RAY_REQUIRED=1 still make those parts required outside CI as well.
"""

import os

import pytest

ABSENT_TAG = "[absent: "

# The parts above (crates/pcam-core/src/absent.rs has the same list): a name not here is a typo.
PARTS = ("shared-data", "onnx", "open3d", "pcam-bin", "ray", "bf16", "avx512", "amx", "posix",
         "cpu-only")


def _known(part: str):
    if part not in PARTS:
        raise ValueError(f"unknown part {part!r} (absent_parts.PARTS: {', '.join(PARTS)})")


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def declared_absent() -> set:
    return set(os.environ.get("PCAM_ABSENT", "").replace(",", " ").split())


def absent(part: str, why: str, module_level: bool = False):
    """Skip (or, in CI, fail unless PCAM_ABSENT names ``part``): ``part`` is not here."""
    _known(part)
    message = f"{ABSENT_TAG}{part}] {why}"
    if in_ci() and part not in declared_absent():
        pytest.fail(f"{message}; CI is set and PCAM_ABSENT={os.environ.get('PCAM_ABSENT', '')!r} "
                    f"does not name {part!r}", pytrace=False)
    pytest.skip(message, allow_module_level=module_level)


def import_or_absent(module: str, part: str):
    """``pytest.importorskip`` through :func:`absent` (call at module level)."""
    import importlib
    try:
        return importlib.import_module(module)
    except ImportError as e:
        absent(part, f"cannot import {module}: {e}", module_level=True)


def present_or_absent(part: str, present: bool, why: str) -> bool:
    """For an optional part inside a test that runs anyway: ``present``, failing in CI when the
    part is missing and not declared absent."""
    _known(part)
    if not present and in_ci() and part not in declared_absent():
        pytest.fail(f"{ABSENT_TAG}{part}] {why}; CI is set and PCAM_ABSENT does not name {part!r}",
                    pytrace=False)
    return present


def _skip_reason(report) -> str:
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        return str(longrepr[2])
    return str(longrepr)


def _undeclared(reason: str) -> bool:
    text = reason.split("Skipped: ", 1)[-1]
    if text.startswith(ABSENT_TAG):
        return text[len(ABSENT_TAG):].split("]", 1)[0] not in declared_absent()
    return True


def _fail_undeclared_skip(report):
    if in_ci() and report.skipped and not hasattr(report, "wasxfail"):
        reason = _skip_reason(report)
        if _undeclared(reason):
            report.outcome = "failed"
            report.longrepr = (f"skipped in CI without a declared absent part: {reason} "
                               f"(PCAM_ABSENT={os.environ.get('PCAM_ABSENT', '')!r}; see training/tests/absent_parts.py)")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _fail_undeclared_skip(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _fail_undeclared_skip(outcome.get_result())
