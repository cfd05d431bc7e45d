"""``manifest.json``: what a dataset folder holds, written atomically.

Schema (``format`` ``data_synth/1``)::

    {"format": "data_synth/1",
     "diffshade_version": "0.1.0",
     "settings": {"n": 2, "seed": 0, "preset": "general", "noise": "none",
                  "bits": "float", "size": 64},
     "complete": true,
     "samples": [
       {"id": "s000000", "index": 0, "model": null, "model_params": null,
        "truth": {"material.diffuse": [0.5, 0.4, 0.3], ...},
        "views": [
          {"scene": "s000000/v0.json",
           "images": {"exr": "s000000/v0.exr", "png": "s000000/v0.png"},
           "sha256": {"s000000/v0.json": "...", "s000000/v0.exr": "...", ...},
           "truth": {...}}]}]}

Paths are relative to the folder, with ``/``. ``images.png`` is there only with
``bits`` "8". A sample's ``truth`` holds the parameters shared by all its views; each
view's ``truth`` holds all of that view's. Samples are listed in index order and
only once all their files are written; ``complete`` is false until every sample is.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path, PurePosixPath
from typing import Any

from diffshade._io import atomic_write

FORMAT = "data_synth/1"
MANIFEST = "manifest.json"
SETTINGS = ("n", "seed", "preset", "noise", "bits", "size")


class DatasetError(ValueError):
    """A dataset folder that cannot be used: missing or corrupt files, a bad manifest,
    or a folder that holds another dataset."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _dump(x: Any, level: int) -> str:
    """JSON with one key per line and short lists of numbers on one line."""
    pad, inner = " " * level, " " * (level + 1)
    if isinstance(x, dict) and x:
        items = (f"{inner}{json.dumps(k)}: {_dump(v, level + 1)}" for k, v in x.items())
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(x, list) and any(isinstance(v, dict | list) for v in x):
        items = (inner + _dump(v, level + 1) for v in x)
        return "[\n" + ",\n".join(items) + "\n" + pad + "]"
    return json.dumps(x, allow_nan=False)


def to_json(manifest: dict) -> str:
    """The manifest's text (deterministic: keys in insertion order, floats as repr)."""
    return _dump(manifest, 0) + "\n"


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, sync it, and rename it into
    place: readers see the old file or the new one, never a part."""

    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())

    atomic_write(path, write)


def read_manifest(root: Path) -> dict | None:
    """The parsed manifest of ``root``, or None if there is none."""
    path = root / MANIFEST
    if not path.exists():
        return None
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise DatasetError(f"{path}: not a readable manifest ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise DatasetError(f"{path}: format must be {FORMAT!r}, got {got!r}")
    for key in ("settings", "samples"):
        if key not in manifest:
            raise DatasetError(f"{path}: the manifest has no {key!r}")
    if not isinstance(manifest["samples"], list):
        raise DatasetError(f"{path}: 'samples' must be a list")
    if not isinstance(manifest["settings"], dict):
        raise DatasetError(f"{path}: 'settings' must be an object")
    return manifest


def differences(found: dict, wanted: dict) -> list[str]:
    """The settings (and diffshade version) in which two manifests differ, as phrases."""
    out = []
    for key in SETTINGS:
        a, b = found.get("settings", {}).get(key), wanted["settings"][key]
        if a != b:
            out.append(f"{key} {a!r} there, {b!r} here")
    if found.get("diffshade_version") != wanted["diffshade_version"]:
        out.append(
            f"diffshade {found.get('diffshade_version')!r} there, "
            f"{wanted['diffshade_version']!r} here"
        )
    return out


def relative(root: Path, rel: Any, where: str) -> Path:
    """``root / rel`` for a manifest path, which must be relative and stay inside root."""
    if not isinstance(rel, str) or not rel:
        raise DatasetError(f"{root / MANIFEST}: {where}: expected a relative path, got {rel!r}")
    p = PurePosixPath(rel)
    if p.is_absolute() or ".." in p.parts:
        raise DatasetError(f"{root / MANIFEST}: {where}: path {rel!r} leaves the dataset folder")
    return root.joinpath(*p.parts)


def view_files(view: dict) -> list[str]:
    """Every file of a manifest view: scene, then images."""
    return [view["scene"], *view["images"].values()]


def check_files(root: Path, entry: dict) -> list[str]:
    """Problems with the files of one manifest sample (missing, corrupt); empty if none."""
    problems = []
    for k, view in enumerate(entry["views"]):
        sums = view["sha256"]
        for rel in view_files(view):
            path = relative(root, rel, f"sample {entry['id']} view {k}")
            if not path.is_file():
                problems.append(f"{path}: missing (listed in {MANIFEST})")
            elif rel not in sums:
                problems.append(f"{path}: no sha256 in {MANIFEST}")
            elif sha256_file(path) != sums[rel]:
                problems.append(f"{path}: corrupt (its sha256 differs from {MANIFEST})")
    return problems
