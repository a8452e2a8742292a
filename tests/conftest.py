# Importing the package first applies its XLA CPU settings before any test touches JAX.
import farc_jax  # noqa: F401
