"""One error family: every message says what went wrong and what to do about it."""


class RishwError(Exception):
    """Base of every error rishw raises on purpose."""


class ConfigError(RishwError, ValueError):
    """A configuration value, flag or input file is not acceptable."""
