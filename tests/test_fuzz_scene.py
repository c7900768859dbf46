"""Fuzzing the scene loader (hypothesis): `difflight.parse_scene` never fails with anything but
`difflight.InputError`, whose message is one line starting with the file name.

Two sources of input:

1. arbitrary JSON (hypothesis' `recursive` strategy), with keys and string values drawn partly
   from the scene format's own vocabulary so that generated documents get past the top level;
2. mutations of a small valid scene (8x6 camera, a primitive and a mesh file, all light types,
   views, every model switch): deleting keys or list items, replacing values with random JSON,
   renaming keys (typos, case changes, other fields' names), perturbing values within their
   kind (numbers to extreme numbers, vectors to other lists), one to four at a time.

Primitive meshes with huge subdivision or section counts would take forever to build, so
examples asking for more than `MAX_SUBDIVISIONS` subdivisions or `MAX_COUNT` segments are
skipped (`assume`); camera sizes are not capped, since `parse_scene` builds no image.
"""

import json
import math

import pytest
from hypothesis import HealthCheck, assume, given, settings, strategies as st

import difflight as dl
from difflight import _scene


# Hypothesis stress: `make test` only. Huge generated numbers make numpy warn about overflow
# on the way to an InputError.
pytestmark = [pytest.mark.slow,
              pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")]

FILE = "fuzz.json"
MAX_SUBDIVISIONS = 3
MAX_COUNT = 64
QUAD_OBJ = "v -0.6 -0.6 0\nv 0.6 -0.6 0\nv 0.6 0.6 0\nv -0.6 0.6 0\nf 1 2 3\nf 1 3 4\n"

VOCABULARY = sorted(
    _scene._TOP_FIELDS | _scene._CAMERA_FIELDS | _scene._OBJECT_FIELDS
    | _scene._MATERIAL_FIELDS | _scene._VIEW_FIELDS
    | set().union(*_scene._LIGHT_FIELDS.values())
    | {"primitive", "file", "subdivisions", "radius", "count", "extents", "height", "sections",
       "major_radius", "minor_radius", "major_sections", "minor_sections", "transform"}
)
WORDS = sorted(
    set(VOCABULARY) | set(_scene._LIGHT_FIELDS)
    | {"icosphere", "uv_sphere", "torus", "box", "cylinder", "capsule", "perspective",
       "orthographic", "smooth", "flat", "blinn", "phong", "gouraud", "red", "green",
       "meshes/quad.obj", "quad.obj", "t.exr", ""}
)


def _settings(n: int):
    return settings(
        max_examples=n, deadline=None, database=None, print_blob=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                               HealthCheck.data_too_large],
    )


def _valid_scene() -> dict:
    return {
        "version": 1,
        "camera": {"eye": [0, 0, 6], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov_y_deg": 40,
                   "width": 8, "height": 6, "projection": "perspective"},
        "objects": [
            {"name": "ball", "mesh": {"primitive": "icosphere", "subdivisions": 1},
             "translate": [-0.9, 0, 0], "rotate_deg": [10, 20, 30], "scale": 0.8,
             "material": "red", "back_material": "green", "normals": "smooth"},
            {"mesh": {"file": "meshes/quad.obj"}, "scale": [1, 2, -1], "material": "green",
             "normals": "flat"},
            {"mesh": {"primitive": "box", "extents": [0.5, 0.5, 0.5]}, "material": "red"},
        ],
        "materials": {
            "red": {"ambient": [0.1, 0, 0], "diffuse": [0.7, 0.2, 0.2],
                    "specular": [0.5, 0.5, 0.5], "emission": [0, 0, 0], "shininess": 40},
            "green": {"diffuse": [0.1, 0.6, 0.3]},
        },
        "lights": [
            {"type": "directional", "direction": [-1, -1, -1], "diffuse": [1, 1, 1]},
            {"type": "point", "position": [3, 3, 3], "attenuation": [1, 0, 0.02],
             "ambient": [0.1, 0.1, 0.1]},
            {"type": "spot", "position": [0, 4, 2], "direction": [0, -1, -0.5],
             "cutoff_deg": 30, "exponent": 8, "specular": [1, 1, 1]},
        ],
        "global_ambient": [0.2, 0.2, 0.2],
        "background": [0, 0, 0.1],
        "local_viewer": True,
        "two_sided": True,
        "separate_specular": False,
        "specular_model": "phong",
        "shading": "gouraud",
        "views": [
            {"target": "t.exr"},
            {"camera": {"eye": [0, 3, 5], "look_at": [0, 0, 0], "width": 4, "height": 3,
                        "projection": "orthographic", "ortho_height": 3},
             "lights": [{"type": "point", "position": [0, 5, 5]}], "global_ambient": [0, 0, 0]},
        ],
    }


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """The folder relative mesh paths resolve against (holds meshes/quad.obj)."""
    path = tmp_path_factory.mktemp("fuzz")
    (path / "meshes").mkdir()
    (path / "meshes" / "quad.obj").write_text(QUAD_OBJ)
    return path


def _too_slow(value) -> bool:
    """Whether any primitive in `value` asks for more than the capped subdivisions or counts."""
    if isinstance(value, list):
        return any(_too_slow(v) for v in value)
    if not isinstance(value, dict):
        return False
    if "primitive" in value:
        for key, v in value.items():
            numbers = v if isinstance(v, list) else [v]
            cap = MAX_SUBDIVISIONS if key == "subdivisions" else MAX_COUNT
            for x in numbers:
                if isinstance(x, int | float) and not isinstance(x, bool):
                    # (math.isfinite of an int past float's range raises OverflowError)
                    if (isinstance(x, float) and not math.isfinite(x)) or abs(x) > cap:
                        if key not in ("radius", "height", "extents", "major_radius",
                                       "minor_radius", "transform"):
                            return True
    return any(_too_slow(v) for v in value.values())


def _check(data, folder) -> str:
    """Parse `data`; only `InputError` may come out, one line, starting with the file name."""
    try:
        scene = dl.parse_scene(data, file=FILE, folder=folder)
    except dl.InputError as e:
        message = str(e)
        assert "\n" not in message and "\r" not in message, repr(message)
        assert message.startswith(f"{FILE}: "), repr(message)
        return "rejected"
    except Exception as e:  # anything else is the bug this test looks for
        raise AssertionError(f"parse_scene raised {type(e).__name__}: {e}") from e
    assert isinstance(scene, dl.Scene)
    return "parsed"


def _report(report_line, name, outcomes, expected):
    count = sum(outcomes.values())
    report_line(f"[fuzz] {name}: {count} cases ({outcomes['parsed']} parsed, "
                f"{outcomes['rejected']} rejected with InputError)")
    assert count >= expected, f"{name}: only {count} of {expected} cases ran"


_leaves = (
    st.none() | st.booleans() | st.integers() | st.integers(-10, 10)
    | st.floats(allow_nan=True, allow_infinity=True) | st.floats(-10, 10)
    | st.text(max_size=8) | st.sampled_from(WORDS)
)
JSON = st.recursive(
    _leaves,
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.sampled_from(VOCABULARY) | st.text(max_size=6), children, max_size=6),
    max_leaves=24,
)

ARBITRARY_CASES = 400


def test_arbitrary_json_never_crashes(report_line, folder):
    """Any JSON value (scene-like dictionaries included) parses or raises a one-line
    `InputError` naming the file."""
    outcomes = {"parsed": 0, "rejected": 0}

    @_settings(ARBITRARY_CASES)
    @given(data=JSON)
    def prop(data):
        assume(not _too_slow(data))
        outcomes[_check(data, folder)] += 1

    prop()
    _report(report_line, "arbitrary JSON", outcomes, ARBITRARY_CASES)


def _paths(value, prefix=()):
    """Every path (tuple of keys / indices) to a value inside `value`, the root excluded."""
    out = []
    if isinstance(value, dict):
        for key, v in value.items():
            out.append((*prefix, key))
            out += _paths(v, (*prefix, key))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out.append((*prefix, i))
            out += _paths(v, (*prefix, i))
    return out


def _parent(data, path):
    node = data
    for key in path[:-1]:
        node = node[key]
    return node


def _typo(draw, key: str) -> str:
    kind = draw(st.sampled_from(["drop", "swap", "upper", "append", "other", "text"]))
    if kind == "drop" and key:
        i = draw(st.integers(0, len(key) - 1))
        return key[:i] + key[i + 1:]
    if kind == "swap" and len(key) > 1:
        i = draw(st.integers(0, len(key) - 2))
        return key[:i] + key[i + 1] + key[i] + key[i + 2:]
    if kind == "upper":
        return key.upper()
    if kind == "append":
        return key + draw(st.sampled_from(["s", "_", " ", "1"]))
    if kind == "other":
        return draw(st.sampled_from(VOCABULARY))
    return draw(st.text(max_size=6))


NUMBERS = (
    st.integers(-3, 3) | st.integers() | st.floats(allow_nan=True, allow_infinity=True)
    | st.sampled_from([0, 0.0, -0.0, 1e-320, 1e308, 1e39, 10**400, 90, 90.0001, 180, 181])
)


def _like(value):
    """Random JSON of the same kind as `value` (numbers for a number, lists of numbers for a
    list, words for a string), so the mutated scene gets further into the parser."""
    if isinstance(value, bool):
        return st.booleans() | NUMBERS
    if isinstance(value, int | float):
        return NUMBERS
    if isinstance(value, list):
        return st.lists(NUMBERS, max_size=4) | st.lists(NUMBERS, min_size=3, max_size=3)
    if isinstance(value, str):
        return st.sampled_from(WORDS) | st.text(max_size=8)
    return JSON


@st.composite
def _mutated(draw):
    data = _valid_scene()
    for _ in range(draw(st.integers(1, 4))):
        paths = _paths(data)
        op = draw(st.sampled_from(["delete", "replace", "rename", "perturb", "perturb"]))
        if op == "replace" and draw(st.integers(0, 9)) == 0:
            data = draw(JSON)  # the whole document
            continue
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = _parent(data, path)
        key = path[-1]
        if op == "delete":
            del parent[key]
        elif op == "replace":
            parent[key] = draw(JSON)
        elif op == "perturb":  # a value of the same kind: deeper paths get exercised
            parent[key] = draw(_like(parent[key]))
        elif isinstance(parent, dict):
            new = _typo(draw, key)
            value = parent.pop(key)
            parent[new] = value
        else:  # "rename" in a list: swap two items instead
            j = draw(st.integers(0, len(parent) - 1))
            parent[key], parent[j] = parent[j], parent[key]
    return data


MUTATION_CASES = 400


def test_valid_scene_is_still_valid(folder):
    """The base of the mutations parses (so mutations start from a real scene)."""
    assert _check(_valid_scene(), folder) == "parsed"
    # And survives a JSON round trip unchanged.
    assert _check(json.loads(json.dumps(_valid_scene())), folder) == "parsed"


def test_mutated_scenes_never_crash(report_line, folder):
    """Mutations of a valid scene (deleted, replaced, renamed fields) parse or raise a one-line
    `InputError` naming the file."""
    outcomes = {"parsed": 0, "rejected": 0}

    @_settings(MUTATION_CASES)
    @given(data=_mutated())
    def prop(data):
        assume(not _too_slow(data))
        outcomes[_check(data, folder)] += 1

    prop()
    _report(report_line, "mutated scenes", outcomes, MUTATION_CASES)
