"""Error classes of knee_contact.

Every error a user can cause (bad configuration, bad mesh, bad pose, bad model file)
is a subclass of :class:`KneeContactError`, so a command-line tool or a ROS node can
catch one class and report a single readable line.
"""

from __future__ import annotations


class KneeContactError(Exception):
    """Base class of every error raised on bad input."""


class ConfigError(KneeContactError):
    """A configuration file or value is missing, unknown or out of range."""


class GeometryError(KneeContactError):
    """A mesh cannot be read, is empty, has the wrong units or misses a region."""


class ContactError(KneeContactError):
    """A pose cannot be evaluated: NaN, out of range, or penetrates the whole layer."""


class StaticAnalysisError(KneeContactError):
    """A static analysis cannot find the requested equilibrium."""


class ModelMismatchError(KneeContactError):
    """A model (surrogate files, or a published EF model) was built for another configuration."""
