"""Test helpers shipped with the package (need the ``dev`` extra: pytest, hypothesis)."""
