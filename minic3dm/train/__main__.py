"""``python -m minic3dm.train``: train C3DM into a run folder (``minic3dm.cli.train``)."""
import sys

from minic3dm.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
