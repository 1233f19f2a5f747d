"""tubempc: online robust tube-based MPC for time-varying systems.

The pure core. Nothing in this package imports Zenoh; the networked services live in
the sibling package ``services``.
"""

__version__ = "0.1.0"
