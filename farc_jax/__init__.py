"""farc_jax: an end-to-end jitted JAX trainer for PPO, RND and FARCuriosity."""

__version__ = "0.1.0"
