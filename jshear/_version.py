"""The package version, on its own so that any module can read it without importing jshear."""

__version__ = "0.2.0.dev0"
