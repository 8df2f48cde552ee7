"""The exception types the CLI prints as one line (bad user input: exit 2; a service of the run that
cannot be kept up: exit 1), and the check of an output path before the work that fills it."""

import os
from pathlib import Path


class InputError(ValueError):
    """Bad input from a user: a file, a field, a flag. The message says what, where and what was expected."""


class ServiceFailed(RuntimeError):
    """A service of `maopose up` that dies at every start: the message names it and its last log lines."""


def check_writable(flag, path):
    """Refuse, before any work, an output file whose folder is missing or read-only (a run of
    minutes would otherwise end in a traceback and lose what it measured)."""
    if path is None:
        return
    folder = Path(path).resolve().parent
    if not folder.is_dir() or not os.access(folder, os.W_OK):
        raise InputError(f"{flag} {path}: {folder} is not a writable directory")
