"""Files pepperq ships beside its code, found the same way in a checkout and in an installed wheel.

The SQL lives at the top of the repository (``sql/``), where a farm data engineer looks for it.
``pepperq/_sql`` is a symlink to it, so in a checkout (and an editable install) the package reads the
repository's files, and a built wheel carries a copy under ``pepperq/_sql/`` (package data). Both are
reached through :mod:`importlib.resources`, never through a path relative to this file.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

__all__ = ["sql_dir"]


def sql_dir() -> Path:
    """The folder of view definitions (``*.sql``), report macros (``report_*.sql``) and ``queries/``.

    Raises:
        FileNotFoundError: the package was installed without its SQL (a broken build).
    """
    folder = Path(str(importlib.resources.files("pepperq") / "_sql"))
    if not folder.is_dir() or not any(folder.glob("*.sql")):
        raise FileNotFoundError(f"{folder}: pepperq's SQL files are missing (the package was built without sql/)")
    return folder
