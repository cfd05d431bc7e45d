"""diffshade: the OpenGL fixed-function lighting model, differentiable in JAX.

One flat namespace: scene classes (:class:`Scene`, :class:`Material`,
:class:`Light`, ...), the forward model (:func:`render`, :func:`fragments`,
:func:`shade`), the inverse problem (:func:`fit`, :func:`fit_batch`,
:func:`select_model`), and I/O (:func:`load_scene`, :func:`save_scene`,
:func:`read_image`, :func:`write_image`).

The names are loaded on first use (PEP 562): ``import diffshade`` imports neither JAX
nor any other dependency, so ``diffshade --help`` starts at once, and ``ds.render``
imports the forward model without the solvers, trimesh or OpenImageIO. Private
submodules (``ds._fit``) load on first use too.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# Each public name, by the private module that defines it.
_MODULES: dict[str, tuple[str, ...]] = {
    "_batch": ("BatchResult", "fit_batch"),
    "_export": ("enable_cache",),
    "_fit": ("default_solver", "fit", "make_solver", "srgb_to_linear"),
    "_geometry": ("Footprints", "Fragments", "MeshFragments"),
    "_io": (
        "ImageFileError",
        "MissingImageError",
        "load_scene",
        "read_image",
        "read_image_alpha",
        "read_image_scene",
        "save_scene",
        "scene_from_dict",
        "scene_to_dict",
        "to_8bit",
        "write_image",
    ),
    "_lighting": ("Terms",),
    "_memory": ("MemoryLimitError", "max_memory", "set_max_memory"),
    "_mesh": ("GlutSphere", "Icosphere", "Mesh", "MeshData", "UVSphere"),
    "_problem": ("View",),
    "_render": ("fragments", "lighting", "render", "shade"),
    "_report": ("FitResult",),
    "_safe": ("Vec3",),
    "_scene": (
        "Frustum",
        "Light",
        "LightModel",
        "Material",
        "Ortho",
        "Perspective",
        "Scene",
        "Sphere",
        "Viewport",
        "cast",
        "lecture_diffuse",
        "lecture_ortho",
        "lecture_scene",
    ),
    "_select": ("NESTED", "Candidate", "Selection", "select_model"),
    "_solver": ("BoundedLevenbergMarquardt",),
    "_xla": ("set_cpu_flags",),
}
_WHERE = {name: module for module, names in _MODULES.items() for name in names}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is not None:
        value = getattr(importlib.import_module(f".{module}", __name__), name)
    elif name == "__version__":
        from importlib.metadata import PackageNotFoundError, version  # noqa: PLC0415

        try:
            value = version("diffshade")
        except PackageNotFoundError:  # a source tree that is not installed
            value = "0.0.0"
    elif name.startswith("_") and not name.startswith("__"):
        try:  # a private submodule not imported yet, e.g. ds._fit
            return importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__, "__version__"})


if TYPE_CHECKING:
    __version__: str
    from ._batch import BatchResult as BatchResult
    from ._batch import fit_batch as fit_batch
    from ._export import enable_cache as enable_cache
    from ._fit import default_solver as default_solver
    from ._fit import fit as fit
    from ._fit import make_solver as make_solver
    from ._fit import srgb_to_linear as srgb_to_linear
    from ._geometry import Footprints as Footprints
    from ._geometry import Fragments as Fragments
    from ._geometry import MeshFragments as MeshFragments
    from ._io import ImageFileError as ImageFileError
    from ._io import MissingImageError as MissingImageError
    from ._io import load_scene as load_scene
    from ._io import read_image as read_image
    from ._io import read_image_alpha as read_image_alpha
    from ._io import read_image_scene as read_image_scene
    from ._io import save_scene as save_scene
    from ._io import scene_from_dict as scene_from_dict
    from ._io import scene_to_dict as scene_to_dict
    from ._io import to_8bit as to_8bit
    from ._io import write_image as write_image
    from ._lighting import Terms as Terms
    from ._memory import MemoryLimitError as MemoryLimitError
    from ._memory import max_memory as max_memory
    from ._memory import set_max_memory as set_max_memory
    from ._mesh import GlutSphere as GlutSphere
    from ._mesh import Icosphere as Icosphere
    from ._mesh import Mesh as Mesh
    from ._mesh import MeshData as MeshData
    from ._mesh import UVSphere as UVSphere
    from ._problem import View as View
    from ._render import fragments as fragments
    from ._render import lighting as lighting
    from ._render import render as render
    from ._render import shade as shade
    from ._report import FitResult as FitResult
    from ._safe import Vec3 as Vec3
    from ._scene import Frustum as Frustum
    from ._scene import Light as Light
    from ._scene import LightModel as LightModel
    from ._scene import Material as Material
    from ._scene import Ortho as Ortho
    from ._scene import Perspective as Perspective
    from ._scene import Scene as Scene
    from ._scene import Sphere as Sphere
    from ._scene import Viewport as Viewport
    from ._scene import cast as cast
    from ._scene import lecture_diffuse as lecture_diffuse
    from ._scene import lecture_ortho as lecture_ortho
    from ._scene import lecture_scene as lecture_scene
    from ._select import NESTED as NESTED
    from ._select import Candidate as Candidate
    from ._select import Selection as Selection
    from ._select import select_model as select_model
    from ._solver import BoundedLevenbergMarquardt as BoundedLevenbergMarquardt
    from ._xla import set_cpu_flags as set_cpu_flags
