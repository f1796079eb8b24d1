"""The package's error types for bad input: each message is one line naming the field, the value and what is
allowed; the CLI prints it and exits with status 2."""


class SpecError(ValueError):
    """A bad sweep, tuning or parameter file, or a value outside its physical range."""


class UsageError(Exception):
    """Bad command-line input or environment (e.g. JAXBIPED_CPU_DEVICES)."""
