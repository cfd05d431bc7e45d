"""Property-based tests (Hypothesis): valid scenes round-trip through JSON; mutated scene
JSON gives a scene or a ValueError naming a field, never another exception; random
command lines end with exit status 0, 1 or 2 and one line, never a traceback; a
corrupted image or manifest byte gives a clear error.

CI runs a fixed seed and ``FUZZ_EXAMPLES`` examples per test (default 200); for a
longer run: ``FUZZ_EXAMPLES=5000 pytest tests/test_fuzz.py``.
"""

from __future__ import annotations

import copy
import json
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

import data_synth
import diffshade as ds
from diffshade.cli import main as cli_main

from .helpers import synth_dataset

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "200"))
fuzz = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

unit = st.floats(0.0, 1.0, allow_nan=False)
colors = st.one_of(
    unit, st.lists(unit, min_size=3, max_size=3), st.lists(unit, min_size=4, max_size=4)
)


@st.composite
def scene_dicts(draw) -> dict:
    channels = draw(st.sampled_from(["rgb", "mono"]))
    color = unit if channels == "mono" else colors  # a mono scene takes gray colors
    d: dict = {
        "viewport": {"width": draw(st.integers(1, 64)), "height": draw(st.integers(1, 64))},
        "channels": channels,
        "specular_model": draw(st.sampled_from(["blinn", "phong"])),
        "shade_model": draw(st.sampled_from(["smooth", "flat"])),
        "material": {
            "diffuse": draw(color),
            "specular": draw(color),
            "ambient": draw(color),
            "emission": draw(color),
            "shininess": draw(st.floats(0.0, 128.0)),
        },
    }
    lights = []
    for _ in range(draw(st.integers(0, 3))):
        w = draw(st.sampled_from([0.0, 1.0]))
        xyz = draw(st.lists(st.floats(-5, 5), min_size=3, max_size=3))
        if w == 0 and not any(xyz):
            xyz[2] = 1.0
        lights.append(
            {
                "position": [*xyz, w],
                "diffuse": draw(color),
                "spot_cutoff": draw(st.one_of(st.just(180.0), st.floats(0.0, 90.0))),
                "spot_exponent": draw(st.floats(0.0, 128.0)),
                "constant_attenuation": draw(st.floats(0.1, 2.0)),
                "linear_attenuation": draw(st.floats(0.0, 1.0)),
            }
        )
    d["lights"] = lights
    return d


@seed(0)
@fuzz
@given(scene_dicts())
def test_valid_scenes_round_trip_through_json(d):
    scene = ds.load_scene(json.dumps(d))
    text = json.dumps(ds.scene_to_dict(scene))
    again = ds.load_scene(text)
    assert json.dumps(ds.scene_to_dict(again)) == text


# Values a mutation may put in: wrong types, out of range, not finite, huge, nested.
BAD_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.text(max_size=5),
    st.integers(-(10**30), 10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.just(10**400),
    st.lists(st.floats(), max_size=6),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
    st.just([[[[[[0]]]]]]),
)


def _paths(x, prefix=()):
    yield prefix
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _paths(v, (*prefix, i))


@st.composite
def mutated(draw) -> str:
    d = copy.deepcopy(draw(scene_dicts()))
    paths = [p for p in _paths(d) if p]
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(d) if p]
        path = draw(st.sampled_from(paths))
        parent = d
        for key in path[:-1]:
            parent = parent[key]
        how = draw(st.sampled_from(["delete", "replace", "unknown key"]))
        if how == "delete":
            del parent[path[-1]]
        elif how == "replace":
            # A copy: st.just returns one shared object, which a later mutation of this
            # example would otherwise change for every example after it.
            parent[path[-1]] = copy.deepcopy(draw(BAD_VALUES))
        elif isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=6))] = 1
    text = json.dumps(d)
    if draw(st.booleans()):  # a raw-text mutation: deep nesting, NaN, a huge number
        text = draw(
            st.sampled_from(
                [
                    text.replace("1.0", "NaN", 1),
                    text.replace("0.0", "1" + "0" * 400, 1),
                    '{"material": ' + "[" * 50000 + "]" * 50000 + "}",
                    text[: max(1, len(text) // 2)],
                    text.replace("{", '{"material": 1, ', 1),
                ]
            )
        )
    return text


@seed(1)
@fuzz
@given(mutated())
def test_mutated_scene_json_gives_a_scene_or_a_value_error(text):
    try:
        scene = ds.load_scene(text)
    except ValueError as e:
        message = str(e)
        assert message and "\n" not in message.strip()
        return
    assert isinstance(scene, ds.Scene)


# ------------------------------------------------------------------ command lines


WORDS = [
    "render",
    "fit",
    "fit-batch",
    "--free",
    "material.diffuse",
    "material.bogus",
    "--json",
    "--noise",
    "--max-steps",
    "--solver",
    "lm",
    "gn",
    "nope",
    "--chunk",
    "--starts",
    "--dataset",
    "--out",
    "-o",
    "0",
    "-1",
    "nan",
    "1e999",
    "3",
    "x.json",
    "y.exr",
    "--help",
    "--plain",
    "--srgb",
    "--start",
    "neutral",
]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    scene = ds.Scene(viewport=ds.Viewport(8, 8), channels="mono")
    ds.save_scene(scene, root / "x.json")
    ds.write_image(root / "y.exr", np.asarray(ds.render(scene)))
    return root


@seed(2)
@fuzz
@given(st.lists(st.sampled_from(WORDS), max_size=8))
def test_random_command_lines_end_with_one_line_and_a_known_status(files, capsys, argv):
    cwd = os.getcwd()
    os.chdir(files)
    try:
        code = cli_main(argv)
    except SystemExit as e:  # never: main returns its status
        pytest.fail(f"SystemExit({e.code}) escaped main for {argv}")
    finally:
        os.chdir(cwd)
    out, err = capsys.readouterr()
    assert code in (0, 1, 2), (argv, code, err)
    assert "Traceback" not in err, (argv, err)
    if code == 2:
        assert len([line for line in err.splitlines() if line.strip()]) == 1, (argv, err)


# ------------------------------------------------------------ corrupted files


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    return synth_dataset(tmp_path_factory.mktemp("fuzz_data") / "D", 1, 8)


@seed(3)
@fuzz
@given(st.data())
def test_a_corrupted_byte_gives_a_clear_error(small_dataset, tmp_path_factory, data):
    which = data.draw(st.sampled_from(["manifest.json", "s000000/v0.exr", "s000000/v0.json"]))
    original = (small_dataset / which).read_bytes()
    at = data.draw(st.integers(0, len(original) - 1))
    value = data.draw(st.integers(0, 255).filter(lambda b: b != original[at]))
    corrupt = bytearray(original)
    corrupt[at] = value
    copy_root = tmp_path_factory.mktemp("corrupt") / "D"
    for path in small_dataset.rglob("*"):
        dest = copy_root / path.relative_to(small_dataset)
        if path.is_dir():
            dest.mkdir(parents=True, exist_ok=True)
        else:
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(path.read_bytes())
    (copy_root / which).write_bytes(bytes(corrupt))
    try:
        data_synth.load(copy_root)
    except ValueError as e:  # DatasetError and ImageFileError among them
        assert str(e) and "\n" not in str(e).strip()
        return
    # Every image and scene file has its checksum in the manifest, so only a change to
    # the manifest itself (a digit of a truth value, say) can load without an error.
    assert which == "manifest.json"


# ------------------------------------------------------------------ Python API

FREE_CHOICES = st.one_of(
    st.sampled_from(["material.diffuse", "material.diffuse,material.shininess", "", ","]),
    st.text(max_size=12),
    st.none(),
    st.integers(),
    st.lists(st.sampled_from(["material.diffuse", "material.bogus", 3, None]), max_size=3),
)
ODD_NUMBERS = st.one_of(
    st.none(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-3, 3),
    st.text(max_size=3),
)


@seed(4)
@fuzz
@given(
    free=FREE_CHOICES,
    shape=st.sampled_from([(8, 8, 1), (8, 8), (8, 8, 3), (7, 8, 1), (8,), ()]),
    noise=ODD_NUMBERS,
    max_steps=ODD_NUMBERS,
    separable=st.sampled_from(["auto", True, False, "maybe", None]),
)
def test_bad_arguments_to_fit_are_value_errors(free, shape, noise, max_steps, separable):
    scene = ds.Scene(viewport=ds.Viewport(8, 8), channels="mono")
    image = np.full(shape, 0.3)
    try:
        r = ds.fit((scene, image), free, noise=noise, max_steps=max_steps, separable=separable)
    except ValueError as e:
        assert str(e)
        return
    assert isinstance(r, ds.FitResult)
