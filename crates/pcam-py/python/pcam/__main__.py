"""``python -m pcam register SOURCE TARGET [-o OUT.json] ...`` and
``python -m pcam batch PAIRS --out-dir DIR [--ray ADDRESS] ...``."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
