"""Settings from MAOPOSE_* environment variables: the defaults of the flags of every service and of
`maopose up`, read without loading the bus."""

import os

from .errors import InputError


def id_list(text):
    """'0,1,2' -> [0, 1, 2]: the cameras or agents one process serves."""
    return [int(a) for a in text.split(",") if a.strip()]


_EXPECTED = {int: "an integer", float: "a number", id_list: "integers separated by commas, e.g. 0,1,2"}


def env(name, default=None, convert=None):
    """MAOPOSE_<name>, or `default` where it is unset; `convert` (int, float, id_list) reads the text,
    and text it cannot read is refused in one line that names the variable."""
    text = os.environ.get(f"MAOPOSE_{name}")
    if text is None:
        return default
    if convert is None:
        return text
    try:
        return convert(text)
    except ValueError:
        raise InputError(f"MAOPOSE_{name}={text!r}: expected {_EXPECTED[convert]}") from None
