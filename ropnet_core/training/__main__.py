"""``python -m ropnet_core.training`` (also under ``torchrun -m``): ``ropnet-train``."""

from __future__ import annotations

import sys

from ropnet_core.training.cli import main

if __name__ == '__main__':
    sys.exit(main())
