"""The project's exception tree. Every error names what was wrong and what is valid."""

from __future__ import annotations


class WhirlError(Exception):
    """Base of every error whirl raises on purpose."""


class InvalidInputError(WhirlError, ValueError):
    """An array, sample or argument has the wrong shape, type or a non-finite value."""


class OutputPathError(WhirlError):
    """An output path cannot be written as a file: it is a folder, or a folder on its way is a file."""


class GloveFileError(WhirlError):
    """A glove trajectory file is missing, unreadable or does not follow the `.npz` layout."""


class ModelError(WhirlError):
    """A robot model file is missing or does not describe the expected joints and frames."""


class ConfigError(WhirlError, ValueError):
    """A configuration value is out of its valid range or names an unknown choice."""


class CheckpointError(WhirlError):
    """A saved learner file (agent checkpoint, behaviour prior, synergy basis, run progress) is missing,
    truncated, or not of the layout this version writes. `path` names the file."""

    def __init__(self, message: str, path: str | None = None) -> None:
        super().__init__(message if path is None else f"{path}: {message}")
        self.message, self.path = message, path

    def with_hint(self, hint: str) -> CheckpointError:
        """The same error with what the caller's user can do about it appended."""
        return CheckpointError(f"{self.message}; {hint}", self.path)


class CalibrationError(WhirlError):
    """A calibration cannot be fitted from the given postures."""


class CalibrationFileError(CalibrationError):
    """A calibration file is unreadable, truncated, of another version, or has an invalid field.

    `field` names the offending field (dotted path) when one can be named.
    """

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message if field is None else f"{field}: {message}")
        self.field = field
