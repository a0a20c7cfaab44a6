"""EvA-RL training: the A2C + predictability-penalty algorithm and the driver that runs, checkpoints and resumes it.

`evagate.train` is also the Python API's training function (`evagate.api.train`). Importing any
module of this package makes Python bind the package to `evagate.train`, over the function, so
the package itself calls the function: `evagate.train(suite, out, ...)` works however often it is
called and whatever was imported before.
"""

from __future__ import annotations

import sys
import types
from typing import Any


class _CallableTrainPackage(types.ModuleType):
    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        from evagate.api import train

        return train(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableTrainPackage
