"""The metrics log of a run: one JSON object per line, appended as it goes, each line whole or not at all."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from polarbev.atomic import atomic_append_text, atomic_write_text


class MetricsLog:
    """Append-only JSONL file at ``path``; :meth:`rows` reads it back (for plots and resume)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def write(self, row: dict[str, Any]) -> None:
        """Append ``row`` as one line.

        Raises:
            DiskFullError: no space (or quota) for the line; the log is left as it was.
        """
        atomic_append_text(self.path, json.dumps(row, sort_keys=True) + "\n")

    def rows(self) -> list[dict[str, Any]]:
        """The complete rows; a last line without its newline (a write cut off by a kill) is left out."""
        if not self.path.exists():
            return []
        complete = self.path.read_text(encoding="utf-8").split("\n")[:-1]
        return [json.loads(line) for line in complete if line.strip()]

    def truncate_after(self, step: int) -> None:
        """Drop rows past ``step`` (a resumed run rewrites them), atomically."""
        kept = [row for row in self.rows() if row.get("step", 0) <= step]
        atomic_write_text(self.path, "".join(json.dumps(row, sort_keys=True) + "\n" for row in kept))
