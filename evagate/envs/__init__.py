"""Environment adapters. This package's `__init__` imports nothing heavy: `ids` is used by
`suite.py`, which must stay free of JAX; adapters are built through `registry.make_env`."""
