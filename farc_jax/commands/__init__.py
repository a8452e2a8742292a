"""The `farc` commands, one module each: a thin main that parses its arguments, calls the library and
turns its errors into exit codes (`farc_jax.cli` dispatches). A command imports only the library,
never another command (tests/test_layout.py)."""
