"""Output folders: created up front, with a one-line user error when that is impossible."""

from __future__ import annotations

import os
from pathlib import Path

from smc_hil.errors import UserError


def prepare_out_dir(path: str | Path, flag: str = "--out") -> Path:
    """Create ``path`` (and its parents) for writing; raise :class:`UserError` naming ``flag``.

    Call it only after every input has been validated, so that a rejected run writes nothing.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UserError(f"{flag}: {out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{flag}: cannot create {out}: {exc.strerror or exc}") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise UserError(f"{flag}: {out} is not writable")
    return out
