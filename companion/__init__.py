"""The companion daemon: configuration, CLI, life cycle, recorder. Nothing runs at import."""

__version__ = "0.1.0"
