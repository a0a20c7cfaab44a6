"""evagate: deployment gating for RL policies with Evaluation-Aware RL (EvA-RL).

Importing the package is cheap: JAX is only imported by the modules that compute.
"""

__version__ = "0.1.0"
