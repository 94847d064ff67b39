"""The package version (one owner; imported by every module that records it)."""

__version__ = "0.1.0"
