"""navimaster_jax: NaviMaster (GRPO with a distance-aware reward for GUI and embodied navigation) in JAX."""

__version__ = "0.1.0"
