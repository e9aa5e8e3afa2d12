"""HLoc matcher "mgnet": nearest-neighbour matches filtered by MGNet, as `hloc.matchers.mgnet`.

Never imported under its own name: the import hook (mgnet_hloc/hloc_plugin.py) runs this file
as `hloc.matchers.mgnet`, so that HLoc's `dynamic_load(matchers, "mgnet")` finds the one
BaseModel subclass below. Its conf is HLoc's `conf["model"]`; every option but HLoc's "name"
goes to mgnet_hloc.matcher.MGNetMatcher, which holds the defaults and rejects unknown options.
"""

from hloc.utils.base_model import BaseModel

from mgnet_hloc.matcher import MGNetMatcher


class MGNet(BaseModel):
    """MGNetMatcher behind HLoc's matcher interface (matches0, matching_scores0)."""

    default_conf = {}
    required_inputs = [
        "keypoints0",
        "keypoints1",
        "descriptors0",
        "descriptors1",
        "image_size0",
        "image_size1",
    ]

    def _init(self, conf):
        self.matcher = MGNetMatcher({k: v for k, v in conf.items() if k != "name"})

    def _forward(self, data):
        return self.matcher(data)

    def to(self, *args, **kwargs):
        """HLoc moves the matcher to its own device; a "device" in the conf keeps MGNet there
        (the matcher moves the inputs to it)."""
        if self.conf.get("device") is not None:
            return self
        return super().to(*args, **kwargs)
