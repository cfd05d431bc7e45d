"""Start-up: ``import diffshade`` loads no dependency, ``diffshade --help`` and usage errors
never load JAX, and each name loads only what it needs (checked in fresh processes, since
this one has JAX loaded by ``conftest.py``)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import diffshade as ds

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("jax", "numpy", "equinox", "optimistix", "lineax", "trimesh", "OpenImageIO", "skimage")

# The public names; `from diffshade import X` and `ds.X` must keep working for each.
PUBLIC = """
BatchResult BoundedLevenbergMarquardt Candidate FitResult Footprints Fragments Frustum
GlutSphere Icosphere ImageFileError Light LightModel Material MemoryLimitError Mesh MeshData
MeshFragments MissingImageError NESTED Ortho Perspective Scene Selection Sphere Terms
UVSphere Vec3 View Viewport cast default_solver enable_cache fit fit_batch fragments lecture_diffuse
lecture_ortho lecture_scene lighting load_scene make_solver max_memory read_image
read_image_alpha read_image_scene render save_scene scene_from_dict scene_to_dict
select_model set_cpu_flags set_max_memory shade srgb_to_linear to_8bit write_image
""".split()


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    return env


def _python(*args: str, timeout: int = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *args],
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _loaded_after(code: str) -> dict:
    """Run ``code`` in a fresh process; which of :data:`HEAVY` it loaded, and ``result``
    (a value the code left in a variable of that name)."""
    script = (
        "import json, sys\nresult = None\n"
        + code
        + f"\nprint(json.dumps({{'loaded': [m for m in {HEAVY!r} if m in sys.modules], "
        "'result': result}))"
    )
    r = _python("-c", script)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_import_loads_no_dependency():
    out = _loaded_after("import diffshade as ds\nresult = ds.__version__")
    assert out["loaded"] == []
    assert out["result"] == ds.__version__


HELP = [["--help"], ["-h"], *[[c, "--help"] for c in ("render", "fit", "fit-batch", "demo")]]
VIEW = ["fit", "--free", "material.diffuse", "s.json", "t.exr"]
USAGE = [
    [],  # no command
    ["paint"],  # no such command
    ["render", "s.json"],  # -o missing
    ["fit", "s.json", "t.exr"],  # --free missing
    ["fit-batch"],  # --dataset missing
    [*VIEW, "--noise", "-1"],
    [*VIEW, "--noise", "nan"],
    [*VIEW, "--max-steps", "0"],
    [*VIEW, "--solver", "newton"],
    ["render", "s.json", "-o", "x.png", "--max-memory", "lots"],
    ["fit-batch", "--dataset", "d", "--chunk", "1.5"],
    # checked by the command, before it loads anything
    ["render", "s.json", "-o", "x.tif"],
    ["fit", "--free", "material.diffuse", "s.json"],  # a scene without its image
    [*VIEW, "--write-fit", "f.tif"],
    [*VIEW, "--mask", "a.png", "--mask", "b.png"],  # two masks for one view
]


@pytest.mark.parametrize(
    "argv, status",
    [(a, 0) for a in HELP] + [(a, 2) for a in USAGE],
    ids=lambda x: (" ".join(x) or "(none)") if isinstance(x, list) else None,
)
def test_help_and_usage_errors_do_not_load_jax(argv, status):
    code = (
        "import contextlib, io\nfrom diffshade.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):"
        f"\n    result = main({argv!r})"
    )
    out = _loaded_after(code)
    assert out["result"] == status
    assert out["loaded"] == []


def test_python_m_diffshade_help_imports_no_jax():
    r = _python("-X", "importtime", "-m", "diffshade", "--help")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: diffshade")
    modules = [
        line.rsplit("|", 1)[1].strip()
        for line in r.stderr.splitlines()
        if line.startswith("import time:") and "|" in line
    ]
    assert "diffshade.cli" in modules
    assert not [m for m in modules if m.split(".")[0] in HEAVY]


def test_render_loads_no_solver_mesh_or_image_library():
    code = """
import diffshade as ds
image = ds.render(ds.Scene(viewport=ds.Viewport(8, 6)))
scene = ds.scene_from_dict({"geometry": {"type": "glut_sphere"}})  # the mesh types known
result = [list(image.shape), type(scene.geometry).__name__]
"""
    out = _loaded_after(code)
    assert out["result"] == [[6, 8, 3], "GlutSphere"]
    assert set(out["loaded"]) == {"jax", "numpy", "equinox"}


def test_every_public_name():
    assert sorted(ds.__all__) == sorted(PUBLIC)
    assert set(PUBLIC) <= set(dir(ds))
    ns: dict = {}
    exec("from diffshade import *", ns)  # noqa: S102
    assert set(PUBLIC) <= set(ns)
    for name in PUBLIC:
        value = getattr(ds, name)
        assert value is ns[name]
        owner = getattr(value, "__module__", None)
        if owner is not None and owner.startswith("diffshade._"):
            assert getattr(sys.modules[owner], name) is value


def test_unknown_names_and_private_modules():
    assert ds._fit is sys.modules["diffshade._fit"]  # a submodule as an attribute
    with pytest.raises(AttributeError, match="no attribute 'rendr'"):
        ds.rendr  # noqa: B018
    with pytest.raises(AttributeError, match="no attribute '_nothing'"):
        ds._nothing  # noqa: B018
    with pytest.raises(ImportError):
        exec("from diffshade import rendr", {})  # noqa: S102


# A fit's own programs: the render, the ray cast or the mesh's rasterization, and the
# solves and summaries (made by ``_export.exportable``, each named as its function; a
# batch's are ``_solve_items_impl``, ``_rss_items`` and ``_summarize_items``).
FIT_PROGRAMS = {
    "_solve_lean",
    "_summarize_lean",
    "_solve_separable",
    "_solve_plain",
    "_rss_jit",
    "shininess_scan",
    "summarize",
}
OWN_PROGRAMS = {
    "_render",
    "sphere_fragments",
    "_mesh_stage",
    *FIT_PROGRAMS,
    "_solve_items_impl",
    "_rss_items",
    "_summarize_items",
}


def _program(name: str) -> str:
    """A lowered program's function name (JAX reports ``jit(name)``)."""
    m = re.fullmatch(r"jit\((.*)\)", name)
    return m.group(1) if m else name


@pytest.mark.parametrize(
    "geometry, call, x64",
    [
        ("Sphere", "ds.fit((start, target), FREE)", True),
        ("Sphere", "ds.fit((start, target), FREE)", False),
        ("GlutSphere", "ds.fit((start, target), FREE)", True),
        ("Sphere", "ds.select_model((start, target))", True),
        ("Sphere", "ds.fit_batch([(start, np.stack([target] * 3))], FREE.split(','))", True),
    ],
    ids=["sphere", "sphere-float32", "mesh", "select_model", "fit_batch"],
)
def test_a_first_render_and_fit_lower_only_their_own_programs(geometry, call, x64):
    """A fresh process that makes its scenes, renders one and fits another lowers the
    render, the geometry stage, the solve and the summary, and no small program besides
    (``jnp.ones``, ``jnp.asarray`` of a host array, equinox's promotion of a result, or
    the mesh's transforms run op by op each compile a program per shape and dtype:
    about 20-40 ms apiece). Lowering happens before any compilation cache is read, so
    it is counted whether or not the suite's cache holds the programs."""
    code = f"""
import numpy as np, jax
jax.config.update("jax_enable_x64", {x64})
from jax import monitoring
lowered = []
def listen(event, seconds, **kw):
    if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
        lowered.append(str(kw.get("fun_name")))
monitoring.register_event_duration_secs_listener(listen)
import diffshade as ds
m = ds.Material(diffuse=(0.6, 0.4, 0.3), specular=(0.8, 0.7, 0.9), shininess=25.0)
scene = ds.lecture_scene(geometry=ds.{geometry}(), viewport=ds.Viewport(37, 29), material=m)
target = np.asarray(ds.render(scene))
start = ds.lecture_scene(geometry=ds.{geometry}(), viewport=ds.Viewport(37, 29))
FREE = "material.diffuse,material.specular,material.shininess"
r = {call}
if hasattr(r, "scores"):  # a selection: its chosen fit's rms
    result = [lowered, r.fit.rms]
elif np.ndim(r.values) == 2:  # a batch: its worst item
    result = [lowered, float(np.max(np.abs(r.values[:, :3] / np.array([0.6, 0.4, 0.3]) - 1)))]
else:
    result = [lowered, float(np.max(np.abs(r.values[:3] / np.array([0.6, 0.4, 0.3]) - 1)))]
"""
    out = _loaded_after(code)
    lowered, error = out["result"]
    assert error < (1e-6 if x64 else 1e-4)
    names = [_program(n) for n in lowered]
    assert set(names) <= OWN_PROGRAMS, lowered
    # The listener heard the stages it must have (not vacuous where JAX is silent).
    assert names[0] == "_render", lowered
    assert ("_mesh_stage" if geometry == "GlutSphere" else "sphere_fragments") in names
    if "fit_batch" in call:
        assert "_solve_items_impl" in names, lowered
    else:
        assert FIT_PROGRAMS & set(names), lowered
    if geometry == "Sphere" and call.startswith("ds.fit(("):
        # float64 takes the lean solve and its summary; float32 the separable solve.
        solve = ["_solve_lean", "_summarize_lean"] if x64 else ["_solve_separable", "summarize"]
        assert names == ["_render", "sphere_fragments", *solve], lowered


def test_the_cpu_flags_are_those_the_installed_xla_knows():
    """XLA aborts a process whose ``XLA_FLAGS`` names a flag that it does not know (jaxlib
    0.6.2 and 0.8.0 on the YNNPACK flag): ``set_cpu_flags`` adds a flag only from the
    release :data:`_xla.FLAG_SINCE` gives, and none for a release it cannot read. With
    this jaxlib, a fresh process gets the flags and computes."""
    from jax._src import lib as jax_lib

    from diffshade import _xla

    assert _xla.known_flags((0, 8, 0)) == [] and _xla.known_flags((0, 6, 2)) == []
    assert _xla.known_flags((0, 8, 1)) == _xla.known_flags((0, 10, 2)) == list(_xla.CPU_FLAGS)
    assert _xla.known_flags(()) == []
    code = (
        "import os\nos.environ.pop('XLA_FLAGS', None)  # this suite's, inherited\n"
        "import diffshade as ds\nassert ds.set_cpu_flags()\nimport jax\n"
        "jax.numpy.zeros(1).block_until_ready()\nresult = os.environ['XLA_FLAGS'].split()"
    )
    flags = _loaded_after(code)["result"]
    assert flags == _xla.known_flags(jax_lib.version)


def test_a_first_fit_starts_importing_lapack_on_a_thread_once():
    """``ds.fit`` starts importing SciPy's LAPACK wrappers on a thread of its own (JAX
    imports them when it first lowers a LAPACK call, the report's QR), once per process;
    a render does not."""
    code = """
import sys, threading
import diffshade as ds
from diffshade import _xla
names = []
start = threading.Thread.start
threading.Thread.start = lambda self: names.append(self.name) or start(self)
scene = ds.Scene(viewport=ds.Viewport(24, 24))
image = ds.render(scene)
before = [_xla.LAPACK_MODULE in sys.modules, names.count("diffshade-lapack-import")]
for _ in range(2):
    ds.fit((scene, image), "material.diffuse")
_xla._lapack_import[0].join()
result = [before, names.count("diffshade-lapack-import"), _xla.LAPACK_MODULE in sys.modules]
"""
    out = _loaded_after(code)
    assert out["result"] == [[False, 0], 1, True]
