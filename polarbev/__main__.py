"""``python -m polarbev`` runs the command line (also under ``torchrun``)."""

import sys

from polarbev.cli import main

sys.exit(main())
