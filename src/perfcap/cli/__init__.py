"""Thin command-line modules: parse arguments, call the library, print results."""
