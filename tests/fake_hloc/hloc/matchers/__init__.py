"""Stand-in for `hloc.matchers`: a regular package; each matcher is a module in it."""


def get_matcher(name):
    """HLoc's legacy lookup: the attribute `Model` of `hloc.matchers.<name>`."""
    return __import__(f"{__name__}.{name}", fromlist=[""]).Model
