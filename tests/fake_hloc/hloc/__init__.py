"""Stand-in for HLoc's top-level package: a version and the "hloc" logger."""

import logging

__version__ = "0.0-test"

logger = logging.getLogger("hloc")
