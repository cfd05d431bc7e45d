"""The output file of ``diffshade fit-batch``: JSON lines, locked while a run writes it.

The first line is a header that names the run: the format, the dataset's manifest
checksum, the free parameters, the solver, the starts, the options that change the
fit (``--exclude-edges``, ``--luminance``) and the diffshade version. Each
later line is one item's result (``id`` and the fields of ``fit --json``), appended
and flushed whole.

Resuming keeps the items already there and fits the rest, only when the header is this
run's: a file from another run, or one that is not a fit-batch output at all, is
refused and left as it is. The only change ever made to existing content is to cut a
last line that an interrupted run left incomplete. While a run has the file open it
holds the file's lock (``_lock``): a second run on it stops at once.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import IO, Any

from ._lock import lock

FORMAT = "diffshade/fit-batch/1"


class OutputError(ValueError):
    """An output file that a run may not resume or write."""


def header(
    dataset_sha256: str, free: list[str], solver: str, start: str, starts: int, **options: bool
) -> dict:
    """The run's header; ``options`` (``exclude_edges``, ``luminance``) are named only
    where set, so a run without them reads the same header as before they existed."""
    from . import __version__  # noqa: PLC0415

    return {
        "format": FORMAT,
        "dataset_manifest_sha256": dataset_sha256,
        "free": list(free),
        "solver": solver,
        "start": start,
        "starts": starts,
        **{name: True for name, on in options.items() if on},
        "diffshade_version": __version__,
    }


def dumps(obj: Any) -> str:
    """Strict JSON (``null`` for what is not finite, never ``NaN`` or ``Infinity``)."""
    return json.dumps(strict(obj), allow_nan=False)


def strict(obj: Any) -> Any:
    """``obj`` with every float that is not finite replaced by None."""
    if isinstance(obj, float):
        return obj if obj == obj and abs(obj) != float("inf") else None
    if isinstance(obj, dict):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [strict(v) for v in obj]
    return obj


class Output:
    """``--out``: opened for appending (created if missing) and locked; ``done`` holds
    the ids already in it."""

    def __init__(self, path: str | os.PathLike, head: dict) -> None:
        self.path = Path(path)
        self.file: IO[bytes] = open(self.path, "a+b")  # noqa: SIM115 (closed by close())
        try:
            lock(self.file, f"--out {self.path}")
            self.done = self._resume(head)
        except BaseException:
            self.file.close()
            raise

    def _resume(self, head: dict) -> set[str]:
        self.file.seek(0)
        data = self.file.read()
        if not data:
            self.file.write((dumps(head) + "\n").encode())
            self.file.flush()
            return set()
        first, _, rest = data.partition(b"\n")
        try:
            found = json.loads(first)
        except (ValueError, UnicodeDecodeError):
            found = None
        if not isinstance(found, dict) or found.get("format") != FORMAT:
            raise OutputError(
                f"--out {self.path}: not a fit-batch output (its first line is not a "
                "fit-batch header); it is left as it is: choose another file"
            )
        # Both ways: an option named in only one of the two headers differs too.
        differ = [
            f"{k} {found.get(k)!r} there, {head.get(k)!r} here"
            for k in [*head, *(k for k in found if k not in head)]
            if found.get(k) != head.get(k)
        ]
        if differ:
            raise OutputError(
                f"--out {self.path}: written by another run ({'; '.join(differ)}); it is "
                "left as it is: choose another file, or rerun with that run's settings"
            )
        lines = rest.split(b"\n")
        partial = lines.pop()  # empty where the file ends with a newline
        if partial:  # a line cut short by an interrupted run: cut, and its item redone
            self.file.truncate(len(data) - len(partial))
        done = set()
        for line in lines:
            try:
                item = json.loads(line)
                done.add(item["id"])
            except (ValueError, KeyError, TypeError, UnicodeDecodeError):
                raise OutputError(
                    f"--out {self.path}: a line is not a fit-batch result ({line[:60]!r}); "
                    "it is left as it is: choose another file"
                ) from None
        return done

    def write(self, lines: list[dict]) -> None:
        """Append whole lines and flush them to the file."""
        self.file.write("".join(dumps(x) + "\n" for x in lines).encode())
        self.file.flush()
        os.fsync(self.file.fileno())

    def close(self) -> None:
        self.file.close()
