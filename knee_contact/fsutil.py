"""File-system helpers shared by the commands that write results."""

from __future__ import annotations

from pathlib import Path

from .errors import KneeContactError


def ensure_writable_dir(path: Path, what: str) -> None:
    """Create ``path`` if needed and prove it writable, or raise naming ``what``."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write_probe"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise KneeContactError(f"cannot write {what} to '{path}': {e.strerror or e}") from None
