"""Reproduce the DeePS paper's experiments: `python benchmark.py run|report|diagnostics|speed`.
The code is the bench package (bench/__init__.py lists its modules)."""

import sys

from bench.cli import main

if __name__ == "__main__":
    sys.exit(main())
