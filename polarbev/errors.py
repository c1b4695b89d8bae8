"""The package's exception types: expected failures, raised where the context is known.

Every type here derives from :class:`PolarBEVError` and from the built-in exception a Python
caller would catch for that fault (``ValueError``, ``TypeError``, ``FileNotFoundError``,
``OSError``, ``RuntimeError``), so library users keep their usual ``except`` clauses while the
command line tells an expected failure from a bug by one base class. Each message names what
was expected and what was found, and the thing it is about: the file, the table and record,
the option or config field, the argument.
"""

from __future__ import annotations


class PolarBEVError(Exception):
    """An expected failure: a user's input, a file, a resource; never a bug. The command line
    prints its message as one line and exits with status 2."""


class InputValueError(PolarBEVError, ValueError):
    """An argument of the right type holds values that cannot be used (a shape, a range,
    non-finite numbers, an empty batch)."""


class InputTypeError(PolarBEVError, TypeError):
    """An argument of the wrong type, dtype or device."""


class OptionError(PolarBEVError, ValueError):
    """A command-line option or configuration field (``--set SECTION.FIELD=VALUE``) with a value
    of the wrong type or out of its range; the message names the option or field."""


class DatasetError(PolarBEVError, ValueError):
    """A dataset file, table or record that cannot be read or breaks its schema; the message names
    the file and, where one is at fault, the record."""


class MissingInputError(PolarBEVError, FileNotFoundError):
    """A file or folder the caller named is not there."""


class DiskFullError(PolarBEVError, OSError):
    """A write failed for want of space (or quota); the previous file is intact."""


class WorkerError(PolarBEVError, RuntimeError):
    """A worker process died (killed, e.g. by the out-of-memory killer) or failed."""


class RunFolderError(PolarBEVError, FileExistsError):
    """A new run was pointed at a folder that already holds one."""


class NonFiniteWeightsError(PolarBEVError, ValueError):
    """A model's weights or buffers hold NaN or infinite values; the message names the tensors."""
