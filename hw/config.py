"""The live system's config file: one TOML file, three tables, read by ``load_config``.

    cfg = load_config("live.toml")          # {"ros": {...}, "safety": {...}, "live": {...}}

Each table is parsed by its own module: ``[ros]`` by ``hw.ros.settings.RosConfig.from_table``,
``[safety]`` by ``hw.safety.limits_from_toml``, ``[live]`` by ``studies.live``; this module only
reads the file and hands the tables over, so that a misspelt table name is an error and not
ignored in silence.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

__all__ = ["SECTIONS", "load_config"]

SECTIONS = ("ros", "safety", "live")  # the tables one config file may have


def load_config(path: str | Path) -> dict[str, dict[str, Any]]:
    """The raw tables of a config file: ``{"ros": {...}, "safety": {...}, "live": {...}}``.

    A missing table is ``{}``; a top-level key other than those of ``SECTIONS`` is a ``ValueError``
    (a misspelt ``[saftey]`` would otherwise be ignored in silence).
    """
    path = Path(path)
    try:
        with path.open("rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML: {e}") from e
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ValueError(f"{path}: unknown table(s) {', '.join(unknown)}; known: {', '.join(SECTIONS)}")
    out = {}
    for name in SECTIONS:
        table = data.get(name, {})
        if not isinstance(table, dict):
            raise ValueError(f"{path}: [{name}] must be a table")
        out[name] = dict(table)
    return out
