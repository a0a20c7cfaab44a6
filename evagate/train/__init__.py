"""EvA-RL training: the A2C + predictability-penalty algorithm and the driver that runs, checkpoints and resumes it.

`evagate.train` is also the Python API's training function: this package is callable
(`evagate/__init__.py` makes it so), and calling it runs `evagate.api.train`.
"""
