"""Stand-in for `hloc.utils.base_model`: HLoc's BaseModel and its dynamic_load lookup."""

import inspect
import sys
from abc import ABCMeta, abstractmethod
from copy import copy

from torch import nn


class BaseModel(nn.Module, metaclass=ABCMeta):
    """A model configured by `default_conf` updated with the conf it is given."""

    default_conf = {}
    required_inputs = []

    def __init__(self, conf):
        super().__init__()
        self.conf = conf = {**self.default_conf, **conf}
        self.required_inputs = copy(self.required_inputs)
        self._init(conf)
        sys.stdout.flush()

    def forward(self, data):
        """Check that every required input is there, then run the model."""
        for key in self.required_inputs:
            assert key in data, f"Missing key {key} in data"
        return self._forward(data)

    @abstractmethod
    def _init(self, conf):
        """Build the model (subclasses)."""

    @abstractmethod
    def _forward(self, data):
        """Run the model (subclasses)."""


def dynamic_load(root, model):
    """The single BaseModel subclass defined in the module `<root>.<model>`."""
    module_name = f"{root.__name__}.{model}"
    module = __import__(module_name, fromlist=[""])
    found = [
        cls
        for _, cls in inspect.getmembers(module, inspect.isclass)
        if cls.__module__ == module_name and issubclass(cls, BaseModel)
    ]
    assert len(found) == 1, found
    return found[0]
