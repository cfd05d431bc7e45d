"""``load``: a dataset folder as a sequence of samples, every file checked.

:func:`load` verifies the sha256 of every listed file (scene JSON and images) and
parses every scene up front, so a missing or corrupt file is reported at once, by
name. Images are read lazily, on the first access of :attr:`View.image`, and kept.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, overload

import numpy as np

import diffshade as ds

from ._manifest import MANIFEST, DatasetError, check_files, read_manifest, relative


@dataclass(frozen=True, eq=False)
class View:
    """One image of a sample: its scene (from the view's JSON file), the image file the
    loader reads (the PNG for 8-bit datasets, else the EXR), every file's path, and the
    view's ground truth (all parameters of its scene)."""

    scene: ds.Scene
    image_path: Path
    scene_path: Path
    exr_path: Path
    png_path: Path | None
    truth: dict[str, Any]

    @functools.cached_property
    def image(self) -> np.ndarray:
        """The image as float32 ``(H, W, C)`` (8-bit files as ``value / 255``), read once."""
        return ds.read_image(self.image_path)


@dataclass(frozen=True, eq=False)
class Sample:
    """One sample: ``id`` (``"s000042"``), ``index``, its ``views``, the ground ``truth``
    shared by all views (parameter name -> value), and for ``nested`` the generating
    ``model`` and its parameter names ``model_params`` (None otherwise)."""

    id: str
    index: int
    views: list[View]
    truth: dict[str, Any]
    model: str | None = None
    model_params: list[str] | None = field(default=None)


class Dataset(Sequence[Sample]):
    """The samples of a dataset folder, with its ``settings``, ``diffshade_version``
    and ``root``."""

    def __init__(self, root: Path, manifest: dict, samples: list[Sample]):
        self.root = root
        self.settings: dict[str, Any] = manifest["settings"]
        self.diffshade_version: str | None = manifest.get("diffshade_version")
        self.complete: bool = bool(manifest.get("complete"))
        self._samples = samples

    @overload
    def __getitem__(self, i: int) -> Sample: ...
    @overload
    def __getitem__(self, i: slice) -> list[Sample]: ...
    def __getitem__(self, i: int | slice) -> Sample | list[Sample]:
        return self._samples[i]

    def __len__(self) -> int:
        return len(self._samples)

    def __iter__(self) -> Iterator[Sample]:
        return iter(self._samples)

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, {len(self)} samples, settings={self.settings})"


def _view(root: Path, entry: dict, k: int, v: dict) -> View:
    where = f"sample {entry['id']} view {k}"
    scene_path = relative(root, v["scene"], where)
    try:
        scene = ds.load_scene(scene_path)
    except ValueError as e:
        raise DatasetError(f"{scene_path}: not a valid scene ({e})") from None
    exr = relative(root, v["images"]["exr"], where)
    png = v["images"].get("png")
    png_path = None if png is None else relative(root, png, where)
    image_path = exr if png_path is None else png_path
    return View(scene, image_path, scene_path, exr, png_path, dict(v["truth"]))


def _sample(root: Path, entry: dict) -> Sample:
    problems = check_files(root, entry)
    if problems:
        raise DatasetError("; ".join(problems))
    views = [_view(root, entry, k, v) for k, v in enumerate(entry["views"])]
    return Sample(
        id=entry["id"],
        index=entry["index"],
        views=views,
        truth=dict(entry["truth"]),
        model=entry.get("model"),
        model_params=entry.get("model_params"),
    )


def load(root: str | os.PathLike, *, partial: bool = False) -> Dataset:
    """The samples of the dataset in folder ``root``, checksums verified.

    Raises :class:`DatasetError` naming any missing or corrupt file, a missing or
    malformed manifest, or (unless ``partial``) a dataset whose generation did not
    finish (``python -m data_synth ... --resume`` completes it).
    """
    root = Path(root)
    manifest = read_manifest(root)
    if manifest is None:
        raise DatasetError(f"{root / MANIFEST}: not found; is {root} a data_synth folder?")
    if not partial and not manifest.get("complete"):
        raise DatasetError(
            f"{root / MANIFEST}: the dataset is incomplete ({len(manifest['samples'])} of "
            f"{manifest['settings'].get('n')} samples); complete it with --resume, or pass "
            "partial=True"
        )
    samples = []
    for k, entry in enumerate(manifest["samples"]):
        try:
            samples.append(_sample(root, entry))
        except (KeyError, TypeError, AttributeError) as e:
            raise DatasetError(f"{root / MANIFEST}: samples[{k}] is malformed ({e!r})") from None
    return Dataset(root, manifest, samples)
