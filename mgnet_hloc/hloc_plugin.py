"""The import hook that makes "mgnet" a matcher name in HLoc's own configs.

HLoc finds a matcher by importing `hloc.matchers.<name>` and taking the one subclass of its
BaseModel defined there. Our package installs a `.pth` file (PTH_NAME, one line: PTH_LINE)
into site-packages; at interpreter start it appends to `sys.meta_path` a finder that answers
for the single name `hloc.matchers.mgnet` and imports nothing. Only when that module is
imported (HLoc's `dynamic_load(matchers, "mgnet")`) does the finder import this module and
ask `find_spec`, which loads mgnet_hloc/hloc_matcher.py under HLoc's name. The finder comes
after HLoc's own path search, so a `hloc/matchers/mgnet.py` inside HLoc would win.

Python 3.15 (PEP 829) reads `<name>.start` files of entry points beside `<name>.pth` and
then skips the .pth's import lines; later versions ignore import lines altogether. So the
package also installs START_NAME, whose entry point `register` registers the same finder.
Both files lie in mgnet_hloc/startup/ and the build puts them at the wheel's root
(pyproject.toml, force-include); tests/test_hloc_plugin.py checks they equal PTH_LINE and
START_LINE. This module and the package's __init__ import only the standard library.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
from pathlib import Path

HLOC_MODULE = "hloc.matchers.mgnet"
MATCHER_FILE = Path(__file__).with_name("hloc_matcher.py")

PTH_NAME = "mgnet_hloc-hloc.pth"
# One line (site.py executes .pth lines that start with "import"). It registers the finder
# once, even where site.py reads the .pth twice (seen in a pyenv 3.11 venv); the lambda's
# import of mgnet_hloc.hloc_plugin, and with it torch, happens only for HLOC_MODULE.
PTH_LINE = (
    "import sys; any(type(f).__name__ == 'MGNetHlocFinder' for f in sys.meta_path) or "
    "sys.meta_path.append(type('MGNetHlocFinder', (), {'find_spec': staticmethod("
    "lambda name, path=None, target=None: "
    "__import__('importlib').import_module('mgnet_hloc.hloc_plugin').find_spec(name) "
    f"if name == {HLOC_MODULE!r} else None)}})())\n"
)


START_NAME = "mgnet_hloc-hloc.start"
START_LINE = "mgnet_hloc.hloc_plugin:register\n"


def register() -> None:
    """Register the finder: the .start entry point, or by hand where site-packages' startup
    files are not read (python -S, some embedded interpreters); the same code as the .pth,
    so registering twice is harmless."""
    exec(PTH_LINE)


def find_spec(fullname: str) -> importlib.machinery.ModuleSpec | None:
    """The spec loading hloc_matcher.py as `hloc.matchers.mgnet`; None for any other name."""
    if fullname != HLOC_MODULE:
        return None
    return importlib.util.spec_from_file_location(fullname, MATCHER_FILE)
