import os
import sys

# make ``pcam_train`` importable when pytest runs from the repository root without an install
sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))
