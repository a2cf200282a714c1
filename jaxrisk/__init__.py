"""jaxrisk: online risk-bounded motion planning among drivers of uncertain intent, in JAX.

Types: what enters JAX (jit, vmap, scan, shard_map) is a ``flax.struct.dataclass`` (static
metadata as ``struct.field(pytree_node=False)``); host-side records are NamedTuples or frozen
dataclasses (README, *Layout*).
"""

__version__ = "0.1.0"
