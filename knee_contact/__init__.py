"""knee_contact: elastic-foundation and surrogate contact models of a knee replacement."""

__version__ = "0.1.0"
