"""Typed errors. The CLI turns any `DishError` into one red line and a non-zero exit.

Every message names the file, field or artifact at fault, so a user can act on it.
"""


class DishError(Exception):
    """Base class of every error a user can cause (bad input, missing artifact, ...)."""

    exit_code = 2


class ConfigError(DishError):
    """A config file or override is missing, malformed, has an unknown key or a bad value."""


class ArtifactError(DishError):
    """An artifact does not exist, is incomplete, corrupt, or of the wrong kind."""


class UpToDateError(ArtifactError):
    """The artifact a writer was about to make exists and is up to date (e.g. another process made it
    while this one waited for its lock): reuse it."""


class SchemaError(DishError):
    """A data file has an unknown / newer schema version or a wrong layout."""


class DataError(DishError):
    """Data content is unusable (NaNs, empty, shape mismatch); the message says where."""


class InfeasibleError(DishError):
    """A task the walker cannot do (a path that turns tighter than it can, a path outside the map, a
    generated map with no route for its body): the message says where and by how much."""


class NotBuiltError(DishError):
    """A stage or option whose machinery does not exist yet."""

    exit_code = 3


class Unfinished(DishError):
    """A run stopped after a step that is not finished yet (a time box): rerunning it goes on."""

    exit_code = 4
