"""The compiled (numba) arithmetic: one module an idea; nothing here imports the rest."""
