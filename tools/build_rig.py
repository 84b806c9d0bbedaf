#!/usr/bin/env python3
"""Build the template rig into assets/rig/ (thin wrapper of `avatarbooth rig build`)."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from avatarbooth.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["rig", "build", *sys.argv[1:]]))
