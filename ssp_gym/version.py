"""The package's version, in a module of its own so that any layer can read it without importing
the package's top level (which registers every env, the filtered ones included)."""

__version__ = "0.1.0"
