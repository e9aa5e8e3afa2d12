"""Stand-in for `hloc.utils.parsers`: pair keys and pairs files as HLoc reads them."""

from collections import defaultdict
from pathlib import Path


def parse_retrieval(path):
    """A pairs file ("name0 name1" per line) -> {name0: [name1, ...]} in file order."""
    retrieval = defaultdict(list)
    for line in Path(path).read_text().splitlines():
        if line.strip():
            q, r = line.split()
            retrieval[q].append(r)
    return dict(retrieval)


def names_to_pair(name0, name1, separator="/"):
    """The matches.h5 key of a pair: the names with "/" made "-", joined by `separator`."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0, name1):
    """The older key, joined by "_"."""
    return names_to_pair(name0, name1, separator="_")
