"""The errors the `corr-transfer` command answers in one line with exit status 2 (cli/main.py)."""

from __future__ import annotations

# Errors a user can cause; they get one line and exit status 2, never a traceback. Every such error of
# the core subclasses ValueError (SettingsError, DeviceError, RobotSetError, DatasetError, BagError,
# DemonstrationError, ModelFileError, ConditioningError, ...), so naming it imports none of their modules.
USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError)


class CliError(Exception):
    pass
