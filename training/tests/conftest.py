import os
import sys

# make ``pcam_train`` importable when pytest runs from the repository root without an install
sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

# Parts a machine may lack (shared data, ONNX Runtime, a bf16 CPU, ...): see absent_parts.py.
# The two report hooks turn a skip in CI into a failure unless PCAM_ABSENT declares its part.
from absent_parts import (  # noqa: E402,F401
    absent, import_or_absent, in_ci, present_or_absent, pytest_make_collect_report,
    pytest_runtest_makereport)
