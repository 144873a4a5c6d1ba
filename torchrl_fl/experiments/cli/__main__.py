"""``python -m torchrl_fl.experiments.cli``: the ``torchrl-fl`` command."""

import sys

from torchrl_fl.experiments.cli import main

if __name__ == "__main__":
    sys.exit(main())
