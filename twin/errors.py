"""The project's own exceptions: the CLI turns each into one line and a non-zero exit."""


class TwinError(Exception):
    """Base class for errors a user can act on; the message says what is wrong and what to do."""


class ConfigError(TwinError, ValueError):
    """An argument or configuration value is invalid."""


class DataError(TwinError):
    """An input file or stream is unreadable or does not hold what it should."""


class MissingExtraError(TwinError, ImportError):
    """An optional package needed for the requested feature is not installed."""

    def __init__(self, package: str, feature: str, install: str | None = None) -> None:
        hint = install or f"pip install {package}"
        super().__init__(f"{feature} needs the optional package '{package}': run `{hint}`")


class TwinWarning(UserWarning):
    """A notice for the user (one line) that does not stop the command: the CLI prints it as
    ``twin CMD: note: ...``."""
