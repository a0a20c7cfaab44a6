"""MuJoCo's warnings as Python log records, not a file in the working directory.

MuJoCo's default warning handler prints each warning and appends it to `MUJOCO_LOG.TXT` in the
current directory, so a gate run from a repository's checkout would leave an untracked file there
(Brax's and gymnasium's HalfCheetah models both set a compiler attribute MuJoCo 4 deprecates).
evagate sends them to the `evagate.mujoco` logger instead (Python's last-resort handler prints a
record of level WARNING to stderr when nothing configured logging), unless the process already
installed a MuJoCo warning handler of its own, which is left in place.
"""

from __future__ import annotations

import logging

LOGGER = logging.getLogger("evagate.mujoco")


def log_mujoco_warning(message: str) -> None:
    LOGGER.warning("MuJoCo: %s", message.strip())


def route_mujoco_warnings() -> None:
    """Install `log_mujoco_warning` as MuJoCo's warning handler where none is installed (a no-op
    without MuJoCo). Call it before MuJoCo compiles a model: the warnings come from the compiler."""
    try:
        import mujoco
    except ImportError:
        return
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(log_mujoco_warning)
