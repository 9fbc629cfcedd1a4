"""Exceptions and warnings raised by the offline data layer.

Every validation failure is a :class:`DatasetError`, itself a ``ValueError`` so that callers who only
know the standard library can still catch it. The subclasses let tests (and users) tell the failures
apart without parsing messages. Every message names the source (file path, Minari id or ``"arrays"``),
the key, the first bad index when there is one, and what was expected.
"""


class DatasetError(ValueError):
    """Base class of every error raised while loading or validating an offline dataset."""


class MissingKeyError(DatasetError):
    """A required array (``observations``, ``actions``, ``rewards``, ``terminals``) is absent."""


class LengthMismatchError(DatasetError):
    """Two per-transition arrays have a different number of rows."""


class ShapeError(DatasetError):
    """An array has the wrong number of dimensions or a width that differs from another array."""


class NonFiniteError(DatasetError):
    """NaN, +-inf or an implausibly large value (a sign of corrupt data) in a float array."""


class FlagError(DatasetError):
    """``terminals`` / ``timeouts`` hold values other than 0/1, or no episode end is marked anywhere."""


class SpaceMismatchError(DatasetError):
    """The dataset's observation or action width differs from an environment's spaces."""


class ActionBoundsError(DatasetError):
    """An action lies outside the action space's ``[low, high]`` bounds."""


class UnsafeFileError(DatasetError):
    """The file uses a feature that is refused on purpose: HDF5 external links, external storage,
    virtual datasets, npz object arrays, or a pickle without ``trust_pickle=True``."""


class DatasetTooLargeError(DatasetError):
    """The arrays described by the file's header would not fit in the available memory."""


class CorruptFileError(DatasetError):
    """The file could not be read at all (truncated, not the format its suffix says, fuzzed)."""


class MinariEpisodeError(DatasetError):
    """A Minari episode is inconsistent (e.g. its observation count is not ``len(actions) + 1``)."""


class DatasetWarning(UserWarning):
    """A dataset was repaired at the door (trailing episode closed, terminal+timeout row, clipping)."""


class DatasetNotFoundError(DatasetError):
    """No file at the given path, and no local Minari dataset with that id."""
