"""``generate``: render N samples into a folder, resumably, with the same bytes per seed.

Sample ``k`` is drawn from ``np.random.default_rng([seed, k])`` and the noise of its
view ``v`` from ``np.random.default_rng([seed, k, 1 + v])``, so a sample does not depend
on the others (resuming, or generating one sample alone, gives the same files) and the
noise does not change the scenes. Scenes are rendered in float32 (whatever JAX's
default float is), so a run with ``jax_enable_x64`` writes the same bytes as one
without.

Every file is written to a temporary name and renamed into place, and a sample is
listed in the manifest only after all its files are; the manifest itself is rewritten
atomically every :data:`FLUSH_SECONDS` (less often once rewriting it would take over a
tenth of the time) and when the run ends or fails. A crash therefore loses at most the
last few samples, never lists a half-written file, and ``resume=True`` finishes the job.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

import diffshade as ds
from diffshade._lock import locked_folder
from diffshade._memory import check as check_memory
from diffshade._memory import render_bytes
from diffshade._progress import Progress

from ._manifest import (
    FORMAT,
    MANIFEST,
    DatasetError,
    check_files,
    differences,
    read_manifest,
    sha256_file,
    to_json,
    write_atomic,
)
from ._noise import Noise, add_noise, parse_noise
from ._presets import PRESETS, Context
from ._truth import shared_truth, truth_of

FLUSH_SECONDS = 1.0
BITS = ("float", "8")
MAX_SIZE = 4096
_TEMPORARY = re.compile(r"^\..+\.tmp\.(exr|png|json)$")  # ds.write_image's and ours


class Summary(NamedTuple):
    """What :func:`generate` did: the manifest's path, samples rendered and reused."""

    manifest: Path
    generated: int
    reused: int


def sample_id(index: int) -> str:
    return f"s{index:06d}"


def _integer(name: str, value: Any, minimum: int, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum or (maximum is not None and value > maximum):
        upper = f" and <= {maximum}" if maximum is not None else ""
        raise ValueError(f"{name} must be >= {minimum}{upper}, got {value}")
    return int(value)


def make_settings(
    n: int, seed: int, preset: str, noise: str | Noise | None, bits: str | int, size: int
) -> dict[str, Any]:
    """The manifest's ``settings``, validated; a ValueError names the bad field."""
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    if str(bits) not in BITS:
        raise ValueError(f"bits must be 8 or 'float', got {bits!r}")
    return {
        "n": _integer("n", n, 0, 10**7),
        "seed": _integer("seed", seed, 0, 2**63 - 1),
        "preset": preset,
        "noise": parse_noise(noise).spec,
        "bits": str(bits),
        "size": _integer("size", size, 4, MAX_SIZE),
    }


# ---------------------------------------------------------------------- samples


class Job(NamedTuple):
    root: Path
    settings: dict[str, Any]
    noise: Noise


def _write_view(job: Job, index: int, k: int, scene: ds.Scene) -> dict[str, Any]:
    """Render, add noise, write the view's files; its manifest entry."""
    seed = job.settings["seed"]
    # ds.fragments keeps a mesh's fragments per camera: a preset's meshes rasterize once.
    clean = np.asarray(ds.shade(scene, ds.fragments(scene)))
    image = add_noise(clean, job.noise, np.random.default_rng([seed, index, 1 + k]))
    stem = f"{sample_id(index)}/v{k}"
    images = {"exr": f"{stem}.exr"}
    ds.write_image(job.root / images["exr"], image, scene=scene)
    if job.settings["bits"] == "8":
        images["png"] = f"{stem}.png"
        ds.write_image(job.root / images["png"], image)
    scene_file = f"{stem}.json"
    ds.save_scene(scene, job.root / scene_file)
    files = [scene_file, *images.values()]
    return {
        "scene": scene_file,
        "images": images,
        "sha256": {rel: sha256_file(job.root / rel) for rel in files},
        "truth": truth_of(scene),
    }


def make_sample(job: Job, index: int) -> dict[str, Any]:
    """Draw sample ``index``, write its files, and return its manifest entry."""
    s = job.settings
    rng = np.random.default_rng([s["seed"], index])
    draw = PRESETS[s["preset"]].draw(rng, index, Context(s["size"], ds.fragments))
    (job.root / sample_id(index)).mkdir(exist_ok=True)
    views = [_write_view(job, index, k, scene) for k, scene in enumerate(draw.scenes)]
    return {
        "id": sample_id(index),
        "index": index,
        "model": draw.model,
        "model_params": None if draw.model_params is None else list(draw.model_params),
        "truth": shared_truth([v["truth"] for v in views]),
        "views": views,
    }


# ----------------------------------------------------------------------- folder


def _usable(root: Path, entry: Any, n: int) -> int | None:
    """The index of a manifest sample whose files are all present and intact, else None."""
    try:
        index = entry["index"]
        ok = isinstance(index, int) and 0 <= index < n and entry["id"] == sample_id(index)
        return index if ok and not check_files(root, entry) else None
    except (KeyError, TypeError, AttributeError, DatasetError):
        return None


def _remove_temporaries(root: Path) -> None:
    """Delete temporary files that a killed run left (never listed in a manifest)."""
    for folder in [root, *(p for p in root.iterdir() if p.is_dir())]:
        for p in folder.iterdir():
            if p.is_file() and _TEMPORARY.match(p.name):
                p.unlink()


def prepare(root: Path, wanted: dict, resume: bool) -> dict[int, dict]:
    """Check that ``root`` may receive this dataset; the intact samples to keep."""
    if root.exists() and not root.is_dir():
        raise DatasetError(f"{root}: exists and is not a folder")
    found = read_manifest(root) if root.is_dir() else None
    if found is None:
        if root.is_dir() and any(root.iterdir()):
            raise DatasetError(
                f"{root}: the folder is not empty and holds no {MANIFEST}; choose an empty "
                "or new folder (nothing was changed)"
            )
        return {}
    diff = differences(found, wanted)
    if diff:
        raise DatasetError(
            f"{root}: holds a different dataset ({'; '.join(diff)}); choose another folder "
            "(--resume only completes a dataset with the same settings; nothing was changed)"
        )
    if not resume:
        count = len(found["samples"])
        state = (
            "complete" if found.get("complete") else f"{count} of {wanted['settings']['n']} samples"
        )
        raise DatasetError(
            f"{root}: already holds this dataset ({state}); pass --resume (resume=True) to "
            "complete or repair it, or choose another folder (nothing was changed)"
        )
    _remove_temporaries(root)
    n = wanted["settings"]["n"]
    kept = {}
    for entry in found["samples"]:
        index = _usable(root, entry, n)
        if index is not None:
            kept[index] = entry
    return kept


# --------------------------------------------------------------------- generate


def _manifest(settings: dict, entries: dict[int, dict], complete: bool) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "diffshade_version": ds.__version__,
        "settings": settings,
        "complete": complete,
        "samples": [entries[k] for k in sorted(entries)],
    }


def generate(
    out: str | os.PathLike,
    n: int,
    seed: int,
    preset: str = "general",
    noise: str | Noise | None = None,
    bits: str | int = "float",
    size: int = 64,
    resume: bool = False,
    progress: bool = True,
) -> Summary:
    """Generate ``n`` samples of ``preset`` into the folder ``out`` (created if needed).

    ``noise``: ``None``/``"none"``, ``"gaussian:SIGMA"`` or ``"poisson:PEAK"`` (applied
    to the whole image, background included); ``bits``: ``"float"`` (EXR only) or ``8``
    (EXR of the noisy float image plus its 8-bit PNG); ``size``: the image's width and
    height in pixels. A folder that already holds a manifest is refused unless
    ``resume`` is true and its settings are the same; then intact samples are kept and
    missing or corrupt ones rendered again. ``progress`` draws a bar on stderr.
    Raises :class:`DatasetError` for a folder it may not write into, and
    ``diffshade._lock.InUseError`` while another run holds the folder's lock.
    """
    settings = make_settings(n, seed, preset, noise, bits, size)
    check_memory(f"samples of {size}x{size}", render_bytes(size, size, 4))
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"{root}: exists and is not a folder")
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DatasetError(f"{root}: cannot create the folder ({e.strerror or e})") from None
    # One run at a time per folder: the lock is held from the check to the last write.
    with locked_folder(root):
        return _generate(root, settings, noise, resume, progress)


def _generate(root: Path, settings: dict, noise: Any, resume: bool, progress: bool) -> Summary:
    wanted = _manifest(settings, {}, False)
    entries = prepare(root, wanted, resume)
    reused = len(entries)
    job = Job(root, settings, parse_noise(noise))
    path = root / MANIFEST
    complete = False

    def flush() -> tuple[float, float]:
        """Write the manifest; when it was written and how long that took."""
        start = time.perf_counter()
        write_atomic(path, to_json(_manifest(settings, entries, complete)))
        end = time.perf_counter()
        return end, end - start

    flushed, cost = flush()
    bar = Progress(settings["n"], enabled=progress)
    try:
        for index in range(settings["n"]):
            if index not in entries:
                entries[index] = make_sample(job, index)
                # At most every FLUSH_SECONDS, and at most 10% of the time for big manifests.
                if time.perf_counter() - flushed >= max(FLUSH_SECONDS, 10 * cost):
                    flushed, cost = flush()
            bar.update(index + 1)
        complete = True
    finally:
        flush()
        generated = len(entries) - reused
        note = f"{generated} rendered, {reused} reused" + ("" if complete else ", interrupted")
        bar.close(len(entries), note)
    return Summary(path, generated, reused)
