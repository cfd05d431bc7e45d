"""Triangle-mesh geometries: freeglut's ``glutSolidSphere``, trimesh's icosphere and
UV sphere, and any mesh file trimesh loads.

Each geometry gives its mesh in OpenGL's draw order: vertices and vertex normals in
object coordinates, and triangles whose last vertex is the provoking vertex (the one
GL_FLAT takes its color from). The mesh is built once per geometry and cached.
"""

from __future__ import annotations

import functools
import math
import os
from pathlib import Path
from typing import ClassVar, NamedTuple

import equinox as eqx
import numpy as np

from ._scene import Geometry, register_geometry


class MeshData(NamedTuple):
    """A triangle mesh in draw order: ``vertices`` and ``normals`` ``(V, 3)``,
    ``triangles`` ``(T, 3)`` vertex indices (last = provoking vertex)."""

    vertices: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray


def _check_int(owner: str, name: str, v: object, lo: int, hi: int) -> None:
    if not isinstance(v, int | np.integer) or isinstance(v, bool) or not lo <= v <= hi:
        raise ValueError(f"{owner}.{name} must be an integer in [{lo}, {hi}], got {v!r}")


def _check_radius(owner: str, r: object) -> None:
    if not isinstance(r, int | float) or isinstance(r, bool) or not (math.isfinite(r) and r > 0):
        raise ValueError(f"{owner}.radius must be a finite number > 0, got {r!r}")


def _frozen(*arrays: np.ndarray) -> MeshData:
    for a in arrays:
        a.setflags(write=False)
    return MeshData(*arrays)


# ---------------------------------------------------------------- glutSolidSphere


def _circle_table(n: int, half: bool) -> tuple[np.ndarray, np.ndarray]:
    """freeglut's sine and cosine table: the angle step ``(2 or 1) * pi / n`` in float32,
    times the float32 index, then sin/cos in double, stored as float32; the first and
    the closing entries are exact."""
    f32 = np.float32
    size = abs(n)
    step = f32(f32(1.0 if half else 2.0) * f32(math.pi)) / f32(n)
    angle = (step * np.arange(1, size, dtype=f32)).astype(np.float64)
    sin = np.concatenate([[0.0], np.sin(angle), [0.0]]).astype(f32)
    cos = np.concatenate([[1.0], np.cos(angle), [-1.0 if half else 1.0]]).astype(f32)
    return sin, cos


@functools.cache
def glut_sphere_mesh(radius: float, slices: int, stacks: int) -> MeshData:
    """``glutSolidSphere(radius, slices, stacks)`` exactly as freeglut 3.4 draws it.

    Vertex 0 is the north pole (0, 0, r); rings i = 1..stacks-1 follow at polar angle
    pi i / stacks, each with ``slices`` vertices at azimuth -2 pi j / slices (clockwise
    seen from +z, starting on +x); the south pole is last. Normals are the unit-sphere
    points and vertices are normals times r, in float32 as freeglut computes them. Each
    stack is one triangle strip pairing (lower ring j, upper ring j) for j = 0..slices-1
    and closing on j = 0 (a cap pairs its ring with the pole); GL splits strip
    triangle k into (s[k], s[k+1], s[k+2]) for even k and (s[k+1], s[k], s[k+2]) for odd
    k. For (20, 16): 302 vertices, 640 triangles, 40 of them degenerate.
    """
    f32 = np.float32
    sin1, cos1 = _circle_table(-slices, half=False)
    sin2, cos2 = _circle_table(stacks, half=True)
    i = np.arange(1, stacks)
    j = np.arange(slices)
    ring = np.stack(
        [
            cos1[j][None, :] * sin2[i][:, None],
            sin1[j][None, :] * sin2[i][:, None],
            np.broadcast_to(cos2[i][:, None], (stacks - 1, slices)),
        ],
        axis=-1,
    ).reshape(-1, 3)
    normals = np.concatenate([[[0, 0, 1]], ring, [[0, 0, -1]]]).astype(f32)
    vertices = (normals * f32(radius)).astype(f32)
    last = len(normals) - 1

    def row(k: int) -> np.ndarray:  # row 0 is the north pole, row `stacks` the south pole
        if k == 0:
            return np.zeros(slices, np.int64)
        if k == stacks:
            return np.full(slices, last, np.int64)
        return 1 + (k - 1) * slices + j

    triangles = []
    for k in range(stacks):
        pairs = np.stack([row(k + 1), row(k)], axis=1)
        strip = np.concatenate([pairs.ravel(), pairs[0]])
        for t in range(len(strip) - 2):
            a, b, c = strip[t], strip[t + 1], strip[t + 2]
            triangles.append((a, b, c) if t % 2 == 0 else (b, a, c))
    return _frozen(
        vertices.astype(np.float64), normals.astype(np.float64), np.asarray(triangles, np.int32)
    )


@register_geometry
class GlutSphere(Geometry):
    """freeglut's ``glutSolidSphere(radius, slices, stacks)`` (the lecture's is (1, 20, 16))."""

    radius: float = eqx.field(static=True, default=1.0)
    slices: int = eqx.field(static=True, default=20)
    stacks: int = eqx.field(static=True, default=16)

    type: ClassVar[str] = "glut_sphere"
    keys: ClassVar[tuple[str, ...]] = ("radius", "slices", "stacks")

    def __check_init__(self) -> None:
        _check_radius("GlutSphere", self.radius)
        _check_int("GlutSphere", "slices", self.slices, 1, 4096)
        _check_int("GlutSphere", "stacks", self.stacks, 2, 4096)

    def mesh(self) -> MeshData:
        return glut_sphere_mesh(float(self.radius), int(self.slices), int(self.stacks))


# ------------------------------------------------------------------------ trimesh


def _radial(vertices: np.ndarray, faces: np.ndarray) -> MeshData:
    v = np.asarray(vertices, np.float64)
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    return _frozen(v, n, np.asarray(faces, np.int32))


@functools.cache
def icosphere_mesh(radius: float, subdivisions: int) -> MeshData:
    import trimesh  # noqa: PLC0415

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return _radial(m.vertices, m.faces)


@functools.cache
def uv_sphere_mesh(radius: float, count: tuple[int, int]) -> MeshData:
    import trimesh  # noqa: PLC0415

    m = trimesh.creation.uv_sphere(radius=radius, count=list(count))
    return _radial(m.vertices, m.faces)


@register_geometry
class Icosphere(Geometry):
    """trimesh's icosphere: a subdivided icosahedron, with the exact sphere normals."""

    radius: float = eqx.field(static=True, default=1.0)
    subdivisions: int = eqx.field(static=True, default=3)

    type: ClassVar[str] = "icosphere"
    keys: ClassVar[tuple[str, ...]] = ("radius", "subdivisions")

    def __check_init__(self) -> None:
        _check_radius("Icosphere", self.radius)
        _check_int("Icosphere", "subdivisions", self.subdivisions, 0, 7)

    def mesh(self) -> MeshData:
        return icosphere_mesh(float(self.radius), int(self.subdivisions))


@register_geometry
class UVSphere(Geometry):
    """trimesh's UV sphere with ``count = [latitude rows, longitude columns]``."""

    radius: float = eqx.field(static=True, default=1.0)
    count: tuple[int, int] = eqx.field(static=True, default=(32, 32), converter=tuple)

    type: ClassVar[str] = "uv_sphere"
    keys: ClassVar[tuple[str, ...]] = ("radius", "count")

    def __check_init__(self) -> None:
        _check_radius("UVSphere", self.radius)
        if len(self.count) != 2:
            raise ValueError(f"UVSphere.count takes two integers, got {self.count!r}")
        for c in self.count:
            _check_int("UVSphere", "count", c, 3, 4096)

    def mesh(self) -> MeshData:
        return uv_sphere_mesh(float(self.radius), (int(self.count[0]), int(self.count[1])))


@functools.cache
def _load_mesh(path: str, mtime: float) -> MeshData:
    import trimesh  # noqa: PLC0415

    try:
        # Not force="mesh": that path drops the normals a file carries.
        m = trimesh.load(path, process=False)
        if isinstance(m, trimesh.Scene):  # GLB and friends: the scene's meshes, placed
            m = m.to_geometry() if len(m.geometry) else None
    except (ImportError, UnicodeDecodeError):  # bytes it then tried to decode as text
        raise ValueError(
            f"Mesh.path: {path} is not a mesh file that trimesh can read (neither a valid "
            "binary file nor text)"
        ) from None
    except Exception as e:  # trimesh raises many kinds of errors for bad files
        raise ValueError(f"Mesh.path: cannot load {path}: {' '.join(str(e).split())}") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise ValueError(f"Mesh.path: {path} holds no triangles")
    normals = np.asarray(m.vertex_normals, np.float64)  # from the file, else area-weighted
    if not np.all(np.isfinite(normals)) or not np.all(np.isfinite(m.vertices)):
        raise ValueError(f"Mesh.path: {path} has non-finite vertices or normals")
    return _frozen(
        np.asarray(m.vertices, np.float64).copy(), normals.copy(), np.asarray(m.faces, np.int32)
    )


def _folder(base: str | os.PathLike | None) -> str | None:
    return None if base is None else os.fspath(base)


@register_geometry
class Mesh(Geometry):
    """Any mesh trimesh loads (OBJ, PLY, STL, GLB, ...), in the file's vertex and face
    order (loaded with ``process=False``), with the file's vertex normals, or
    area-weighted ones where it has none.

    A relative ``path`` is resolved against the folder ``base`` (None: the current
    folder); :func:`load_scene` sets ``base`` to the scene file's folder. Only ``path``
    is part of the scene's JSON, as written: ``base`` is where this scene was read."""

    path: str = eqx.field(static=True, converter=os.fspath)
    base: str | None = eqx.field(static=True, default=None, converter=_folder)

    type: ClassVar[str] = "mesh"
    keys: ClassVar[tuple[str, ...]] = ("path",)

    @property
    def file(self) -> Path:
        """The mesh file: ``path``, or ``base / path`` for a relative path with a base."""
        path = Path(self.path)
        return path if self.base is None or path.is_absolute() else Path(self.base) / path

    def __check_init__(self) -> None:
        if not self.file.is_file():
            where = "" if str(self.file) == self.path else f" (looked for {self.file})"
            raise ValueError(f"Mesh.path: no such file: {self.path}{where}")

    def mesh(self) -> MeshData:
        file = self.file
        return _load_mesh(str(file.resolve()), file.stat().st_mtime)
