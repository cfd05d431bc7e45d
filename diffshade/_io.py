"""Scenes as JSON with OpenGL names, and images through OpenImageIO.

Every JSON key is optional and takes OpenGL's default; unknown keys are errors
that name the allowed ones. EXR files hold linear float values and the scene
that made them (the string attribute ``diffshade:scene``); PNG files hold 8-bit
framebuffer values ``floor(255 * clamp(c) + 0.5)``, as OpenGL writes them (no
sRGB encoding). A fourth channel is alpha, read and written as stored: straight, not
premultiplied (OpenGL writes the color it computed and the alpha beside it;
OpenImageIO would otherwise premultiply PNG colors on reading and divide them by alpha
on writing). Files are written to a temporary name beside the target and renamed
into place, so a crash never leaves a half-written file under the final name.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from . import _mesh  # noqa: F401  (registers the mesh geometries in GEOMETRIES)
from ._scene import (
    GEOMETRIES,
    PROJECTIONS,
    Geometry,
    Light,
    LightModel,
    Material,
    Scene,
    Viewport,
)

SCENE_ATTRIBUTE = "diffshade:scene"
MAX_SCENE_BYTES = 16 << 20  # a scene file larger than this is refused unread
TEXT_KEYS = ("path",)  # the keys of projections and geometries whose values are not numbers
IMAGE_FORMATS = (".exr", ".png")


class ImageFileError(ValueError):
    """An image file that cannot be read or written."""


class MissingImageError(FileNotFoundError, ImageFileError):
    """An image file that does not exist."""


# ------------------------------------------------------------------------ JSON in


def _check_keys(where: str, d: Any, allowed: tuple[str, ...]) -> None:
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(d).__name__}")
    for key in d:
        if key not in allowed:
            close = difflib.get_close_matches(key, allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(
                f"{where}: unknown key {key!r}{hint}; allowed keys: {', '.join(sorted(allowed))}"
            )


def _build(where: str, cls: type, kwargs: dict) -> Any:
    try:
        return cls(**kwargs)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    except TypeError as e:  # a value of the wrong kind that the class could not take
        raise ValueError(f"{where}: {e}") from None


def _integer(where: str, v: Any) -> Any:
    if isinstance(v, float) and v.is_integer():
        return int(v)
    return v


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _numbers(where: str, d: dict, keys: tuple[str, ...], nullable: tuple[str, ...] = ()) -> None:
    """The values of ``keys`` in ``d`` are JSON numbers or (nested) lists of numbers (a
    string such as "25" is not a number; null is allowed only for ``nullable`` keys)."""

    def numeric(v: Any) -> bool:
        if isinstance(v, list):
            return bool(v) and all(numeric(x) for x in v)
        return _is_number(v)

    for key in keys:
        if key not in d or (d[key] is None and key in nullable):
            continue
        v = d[key]
        if not numeric(v):
            raise ValueError(
                f"{where}.{key}: expected a number or a list of numbers, got {_show(v)}"
            )


def _show(v: Any) -> str:
    """A JSON value as written (null, strings quoted), cut short."""
    text = json.dumps(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _material(where: str, d: Any) -> Material:
    _check_keys(where, d, (*Material.colors, "shininess"))
    _numbers(where, d, (*Material.colors, "shininess"))
    return _build(where, Material, d)


def _tagged(
    where: str, d: Any, kinds: dict[str, type], default: str, base: str | None = None
) -> Any:
    """The object of type ``d["type"]``; ``base`` goes to a type that has a ``base`` field
    (the folder its relative paths are resolved against)."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(d).__name__}")
    d = dict(d)
    kind = d.pop("type", default)
    if kind not in kinds:
        raise ValueError(f"{where}.type must be one of {', '.join(kinds)}; got {kind!r}")
    cls = kinds[kind]
    _check_keys(where, d, ("type", *cls.keys))
    _numbers(where, d, tuple(k for k in cls.keys if k not in TEXT_KEYS))
    if base is not None and "base" in {f.name for f in dataclasses.fields(cls)}:
        d["base"] = base
    return _build(where, cls, d)


def scene_from_dict(d: dict, *, base: str | os.PathLike | None = None) -> Scene:
    """Build a :class:`Scene` from its JSON form (module docstring).

    A relative mesh ``path`` is resolved against the folder ``base`` (None: the current
    folder, when the mesh is used)."""
    base = None if base is None else os.fspath(base)
    _check_keys("scene", d, Scene.keys)
    kw: dict[str, Any] = {}
    for key in Scene.switches:
        if key in d:
            kw[key] = d[key]
    if "viewport" in d:
        v = d["viewport"]
        _check_keys("viewport", v, ("width", "height"))
        kw["viewport"] = _build(
            "viewport", Viewport, {k: _integer(f"viewport.{k}", x) for k, x in v.items()}
        )
    if "projection" in d:
        kw["projection"] = _tagged("projection", d["projection"], PROJECTIONS, "ortho")
    if "modelview" in d:
        _numbers("scene", d, ("modelview",))
        kw["modelview"] = d["modelview"]
    if "clear_color" in d:
        _numbers("scene", d, ("clear_color",))
        kw["clear_color"] = d["clear_color"]
    if "light_model" in d:
        lm = d["light_model"]
        _check_keys("light_model", lm, ("ambient", "local_viewer", "two_side", "color_control"))
        _numbers("light_model", lm, ("ambient",))
        kw["light_model"] = _build("light_model", LightModel, lm)
    if "lights" in d:
        lights = d["lights"]
        if not isinstance(lights, list):
            raise ValueError(f"lights: expected a list of lights, got {type(lights).__name__}")
        built = []
        for i, light in enumerate(lights):
            _check_keys(f"lights[{i}]", light, Light.keys)
            _numbers(f"lights[{i}]", light, Light.keys, nullable=("diffuse", "specular"))
            built.append(_build(f"lights[{i}]", Light, light))
        kw["lights"] = built
    if "material" in d:
        kw["material"] = _material("material", d["material"])
    if d.get("back_material") is not None:
        kw["back_material"] = _material("back_material", d["back_material"])
    if "geometry" in d:
        kw["geometry"] = _tagged("geometry", d["geometry"], GEOMETRIES, "sphere", base)
    return _build("scene", Scene, kw)


def load_scene(source: str | os.PathLike | dict) -> Scene:
    """A :class:`Scene` from a JSON file, a JSON string, or an already parsed dict.

    A relative mesh ``path`` in a file is resolved against the file's folder, so a scene
    file finds the meshes beside it from any current folder; in a JSON string or a
    dict it is resolved against the current folder. The path stays as written
    (:func:`scene_to_dict` gives it back unchanged).

    Files are read up to :data:`MAX_SCENE_BYTES`; the JSON must be strict (no
    duplicate keys, no ``NaN``/``Infinity``, numbers as numbers). Every problem is a
    ``ValueError`` (``FileNotFoundError`` for a missing file) that names the file or
    the field."""
    if isinstance(source, dict):
        return scene_from_dict(source)
    base = None
    if not isinstance(source, str | os.PathLike):
        raise ValueError(
            f"scene: expected a file path, a JSON string or a dict, got {type(source).__name__}"
        )
    text = os.fspath(source)
    if isinstance(source, str) and text.lstrip().startswith("{"):
        where = "scene JSON"
    else:
        where = text
        base = os.path.dirname(os.path.abspath(text))
        try:
            with open(source, "rb") as f:
                data = f.read(MAX_SCENE_BYTES + 1)
        except FileNotFoundError:
            raise FileNotFoundError(f"scene file not found: {source}") from None
        except OSError as e:
            raise ValueError(f"cannot read scene file {source}: {e.strerror or e}") from None
        if len(data) > MAX_SCENE_BYTES:
            raise ValueError(
                f"{source}: larger than {MAX_SCENE_BYTES >> 20} MiB, too large for a scene file"
            )
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as e:
            raise ValueError(f"{source}: not UTF-8 text (byte {e.start})") from None
    return scene_from_dict(parse_json(text, where), base=base)


def parse_json(text: str, where: str) -> Any:
    """Strict JSON: duplicate keys, ``NaN``/``Infinity``, numbers of more than 100
    digits and nesting deeper than the parser allows are errors naming ``where``."""

    def pairs(items: list[tuple[str, Any]]) -> dict:
        out: dict = {}
        for k, v in items:
            if k in out:
                raise ValueError(f"{where}: duplicate key {k!r}")
            out[k] = v
        return out

    def constant(name: str) -> Any:
        raise ValueError(f"{where}: {name} is not a JSON number")

    def integer(digits: str) -> int:
        if len(digits) > 100:
            raise ValueError(f"{where}: a number with {len(digits)} digits is too large")
        return int(digits)

    def real(digits: str) -> float:
        v = float(digits)
        if not math.isfinite(v):
            raise ValueError(f"{where}: the number {digits[:30]} is too large")
        return v

    try:
        return json.loads(
            text,
            object_pairs_hook=pairs,
            parse_constant=constant,
            parse_int=integer,
            parse_float=real,
        )
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}: not valid JSON ({e})") from None
    except RecursionError:
        raise ValueError(f"{where}: nested too deeply") from None


# ----------------------------------------------------------------------- JSON out


def _plain(x: Any) -> Any:
    if isinstance(x, jax.Array | np.ndarray):
        a = np.asarray(x, dtype=float)
        return float(a) if a.ndim == 0 else a.tolist()
    return x


def _fields(obj: Any, keys: tuple[str, ...]) -> dict[str, Any]:
    return {k: _plain(getattr(obj, k)) for k in keys}


def scene_to_dict(scene: Scene) -> dict:
    """The JSON form of ``scene``, every key explicit (``samples_per_pixel`` only where it
    is not 1, so that scenes written before it existed keep their bytes)."""
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(scene)):
        raise ValueError("scene_to_dict needs concrete values, not traced ones")
    mkeys = (*Material.colors, "shininess")
    geometry: Geometry = scene.geometry
    return {
        "viewport": {"width": scene.viewport.width, "height": scene.viewport.height},
        "clear_color": _plain(scene.clear_color),
        "projection": {
            "type": scene.projection.type,
            **_fields(scene.projection, scene.projection.keys),
        },
        "modelview": _plain(scene.modelview),
        "shade_model": scene.shade_model,
        "specular_model": scene.specular_model,
        "channels": scene.channels,
        "clamp": scene.clamp,
        "normalize": scene.normalize,
        "light_model": {
            "ambient": _plain(scene.light_model.ambient),
            "local_viewer": scene.light_model.local_viewer,
            "two_side": scene.light_model.two_side,
            "color_control": scene.light_model.color_control,
        },
        "lights": [_fields(light, Light.keys) for light in scene.lights],
        "material": _fields(scene.material, mkeys),
        "back_material": None
        if scene.back_material is None
        else _fields(scene.back_material, mkeys),
        "geometry": {"type": geometry.type, **_fields(geometry, geometry.keys)},
    } | ({} if scene.samples_per_pixel == 1 else {"samples_per_pixel": scene.samples_per_pixel})


def scene_to_json(scene: Scene) -> str:
    return json.dumps(scene_to_dict(scene), indent=2)


def atomic_write(path: str | os.PathLike, write: Any, suffix: str | None = None) -> None:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then rename it into
    place. The temporary name keeps ``path``'s extension (OpenImageIO picks its
    writer by extension); on any error it is removed."""
    path = Path(path)
    suffix = path.suffix if suffix is None else suffix
    folder = path.parent
    if not folder.is_dir():
        what = "is not a folder" if folder.exists() else "does not exist"
        raise FileNotFoundError(f"{path}: the output folder {folder} {what}")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder, not a file")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_scene(scene: Scene, path: str | os.PathLike) -> None:
    """Write ``scene`` as JSON (every key explicit); :func:`load_scene` reads it back."""
    text = scene_to_json(scene) + "\n"
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


# ------------------------------------------------------------------------- images


def _oiio():
    import OpenImageIO as oiio  # noqa: PLC0415  (a large extension: loaded when used)

    return oiio


def to_8bit(image: np.ndarray) -> np.ndarray:
    """Framebuffer values ``floor(255 * clamp(c, 0, 1) + 0.5)`` (round half up, as GL)."""
    return np.floor(255.0 * np.clip(np.asarray(image, dtype=np.float64), 0.0, 1.0) + 0.5).astype(
        np.uint8
    )


def _as_hwc(image: Any) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[-1] not in (1, 3, 4):
        raise ValueError(
            f"image must have shape (height, width) or (height, width, 1|3|4), got {a.shape}"
        )
    return a


def write_image(path: str | os.PathLike, image: Any, scene: Scene | None = None) -> None:
    """Write an ``(H, W, C)`` image (row 0 at the top) as EXR (float) or PNG (8-bit).

    A fourth channel is alpha, written as given, and the colors as given beside it
    (straight alpha, as OpenGL's framebuffer holds them). ``scene``, if given, is
    stored in an EXR header as ``diffshade:scene``. The EXR ``DateTime`` attribute is
    fixed, so equal images give equal bytes.
    """
    if not isinstance(path, str | os.PathLike):
        raise ImageFileError(f"image path: expected a file path, got {type(path).__name__}")
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in IMAGE_FORMATS:
        raise ImageFileError(
            f"{path}: unsupported image format {ext or '(none)'}; allowed: "
            f"{', '.join(IMAGE_FORMATS)}"
        )
    a = _as_hwc(image)
    if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
        bad = int(np.sum(~np.isfinite(a)))
        raise ValueError(f"{path}: image has {bad} non-finite values; refusing to write it")
    h, w, c = a.shape
    oiio = _oiio()
    if ext == ".exr":
        with np.errstate(over="ignore"):
            data = np.ascontiguousarray(a, dtype=np.float32)
        if not np.all(np.isfinite(data)):
            raise ValueError(
                f"{path}: image has values beyond float32's range (about 3.4e38); refusing "
                "to write it"
            )
        spec = oiio.ImageSpec(w, h, c, "float")
        spec.attribute("compression", "zip")
        spec.attribute("DateTime", "1970:01:01 00:00:00")
        if scene is not None:
            spec.attribute(SCENE_ATTRIBUTE, json.dumps(scene_to_dict(scene)))
    else:
        data = a if a.dtype == np.uint8 else to_8bit(a)
        data = np.ascontiguousarray(data)
        spec = oiio.ImageSpec(w, h, c, "uint8")
    spec.attribute("oiio:UnassociatedAlpha", 1)  # the colors as given, not un-premultiplied

    def write(tmp: str) -> None:
        out = oiio.ImageOutput.create(tmp)
        if out is None:
            raise ImageFileError(f"{path}: {_message(oiio.geterror())}")
        try:
            if not out.open(tmp, spec):
                raise ImageFileError(f"{path}: {_message(out.geterror())}")
            if not out.write_image(data):
                raise ImageFileError(f"{path}: {_message(out.geterror())}")
        finally:
            out.close()

    atomic_write(path, write)


def _open(path: str | os.PathLike) -> Any:
    if not isinstance(path, str | os.PathLike):
        raise ImageFileError(f"image path: expected a file path, got {type(path).__name__}")
    path = Path(path)
    if not path.exists():
        raise MissingImageError(2, "image file not found", str(path))
    oiio = _oiio()
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # the colors as stored, not premultiplied
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        why = _message(oiio.geterror()) or "unknown format"
        raise ImageFileError(f"{path}: cannot read image ({why})")
    return inp


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image as a float32 ``(H, W, C)`` array, row 0 at the top.

    8-bit files give ``value / 255`` (the framebuffer value, no sRGB decoding);
    EXR files give their float values. An alpha channel comes as stored, the colors
    not multiplied by it.
    """
    return read_image_alpha(path)[0]


def read_image_alpha(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`read_image`, and the image's alpha channel ``(H, W)`` (None where the file
    has none)."""
    inp = _open(path)
    try:
        spec = inp.spec()
        alpha = spec.alpha_channel
        if spec.format == "uint8":
            data = inp.read_image("uint8")
            a = None if data is None else data.astype(np.float32) / np.float32(255)
        elif spec.format == "uint16":
            data = inp.read_image("uint16")
            a = None if data is None else data.astype(np.float32) / np.float32(65535)
        else:
            a = inp.read_image("float")
        if a is None:
            raise ImageFileError(f"{path}: cannot read image ({_message(inp.geterror())})")
    finally:
        inp.close()
    a = np.asarray(a, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    return a, a[..., alpha] if 0 <= alpha < a.shape[-1] else None


def read_image_scene(path: str | os.PathLike) -> Scene | None:
    """The scene stored in an EXR header by :func:`write_image`, or ``None``; a relative
    mesh path in it is resolved against the image file's folder."""
    inp = _open(path)
    try:
        text = inp.spec().getattribute(SCENE_ATTRIBUTE)
    finally:
        inp.close()
    if text is None:
        return None
    base = os.path.dirname(os.path.abspath(path))
    return scene_from_dict(parse_json(text, f"{path} header"), base=base)


def _message(text: str) -> str:
    """OpenImageIO's error text on one line, each distinct line once."""
    lines = [" ".join(line.split()) for line in (text or "").splitlines()]
    return "; ".join(dict.fromkeys(line for line in lines if line))
