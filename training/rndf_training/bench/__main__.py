"""``python -m rndf_training.bench``: the same as ``rndf-bench``."""

import sys

from rndf_training.bench.cli import main

sys.exit(main())
