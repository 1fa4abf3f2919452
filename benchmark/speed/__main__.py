"""``python -m benchmark.speed [AREA ...]``: every speed benchmark (see :mod:`benchmark.speed`)."""
import sys

from benchmark.speed import main

sys.exit(main())
