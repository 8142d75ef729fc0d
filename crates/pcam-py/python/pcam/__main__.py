"""``python -m pcam register SOURCE TARGET [-o OUT.json] [--num-points N] [--map soft|sparse] ...``"""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
