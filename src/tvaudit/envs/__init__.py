"""Closed-loop env backends: Meta-World (embedded default) and LIBERO (optional)."""
