"""`fitting._cache.Program`: traced programs kept on disk under a key of everything the trace
depends on, loaded instead of traced again, and never shared between different traces."""

import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import dataset

import data_synth
import difflight as dl
import fitting
import fitting._texels as tex
from fitting import _cache
from fitting._cache import Program, _key


class Scaled(eqx.Module):
    """A Module with a static field: its value must be part of the key."""

    values: jax.Array
    power: int = eqx.field(static=True)


TRACES = []


def _polynomial(x: Scaled, offset):
    TRACES.append(x.power)
    return Scaled(x.values ** x.power + offset, x.power), {"sum": jnp.sum(x.values)}


@pytest.fixture
def programs(tmp_path, monkeypatch):
    monkeypatch.setattr(_cache, "_programs", tmp_path / "programs")
    return tmp_path / "programs"


def _key_of(*args):
    leaves, treedef = jax.tree.flatten(args)
    return _key(_polynomial, treedef, leaves)


def test_key_tells_apart_what_changes_a_trace():
    x = Scaled(jnp.arange(3.0), 2)
    assert _key_of(x, 1.0) == _key_of(Scaled(jnp.arange(3.0) + 5, 2), 1.0)  # values: no
    assert len({_key_of(x, 1.0), _key_of(Scaled(jnp.arange(4.0), 2), 1.0),  # shape
                _key_of(Scaled(jnp.arange(3), 2), 1.0),  # dtype
                _key_of(Scaled(jnp.arange(3.0), 3), 1.0),  # a static field
                _key_of(x, 2.0),  # a static argument
                _key_of(x, jnp.asarray(1.0))}) == 6  # traced, not static
    # A lambda or a local function has no name across processes: no key, no disk.
    assert _key_of(x, lambda v: v) is None
    assert _key_of(x, np.sum) is not None


def test_a_program_is_loaded_not_traced_again(programs):
    x = Scaled(jnp.arange(3.0), 3)
    TRACES.clear()
    first = Program(_polynomial)(x, 1.0)
    assert TRACES == [3] and len(list(programs.glob("*.bin"))) == 1
    # A fresh Program (as in a new process) loads it: `_polynomial` is not run again.
    again = Program(_polynomial)
    second = again(Scaled(jnp.arange(3.0) * 2, 3), 1.0)
    assert TRACES == [3]
    np.testing.assert_allclose(second[0].values, (np.arange(3.0) * 2) ** 3 + 1)
    assert second[0].power == 3 and float(second[1]["sum"]) == 6.0
    assert jax.tree.structure(first) == jax.tree.structure(second)
    # Another static: another program.
    again(Scaled(jnp.arange(3.0), 2), 1.0)
    assert TRACES == [3, 2] and len(list(programs.glob("*.bin"))) == 2


def test_an_unreadable_program_is_traced_again(programs):
    x = Scaled(jnp.arange(3.0), 4)
    TRACES.clear()
    Program(_polynomial)(x, 0.0)
    (path,) = programs.glob("*.bin")
    path.write_bytes(b"not a program")
    out = Program(_polynomial)(x, 0.0)
    assert TRACES == [4, 4]
    np.testing.assert_allclose(out[0].values, np.arange(3.0) ** 4)


def test_without_the_cache_it_is_filter_jit(monkeypatch):
    monkeypatch.setattr(_cache, "_programs", None)
    TRACES.clear()
    program = Program(_polynomial)
    program(Scaled(jnp.arange(3.0), 2), 1.0)
    program(Scaled(jnp.arange(3.0) + 1, 2), 1.0)
    assert TRACES == [2]  # jit's own cache in the process


def test_inside_another_trace_it_is_part_of_that_trace(programs):
    program = Program(_polynomial)
    outer = jax.jit(lambda v: program(Scaled(v, 2), 1.0)[0].values)
    np.testing.assert_allclose(outer(jnp.arange(3.0)), np.arange(3.0) ** 2 + 1)
    assert not list(programs.glob("*.bin"))


def _fit_programs() -> list[Program]:
    """Every `Program` of the fitting package (module-level, as a process holds them)."""
    return [obj for name, module in list(sys.modules.items())
            if name.startswith("fitting.") for obj in vars(module).values()
            if isinstance(obj, Program)]


def test_a_textured_fit_loads_its_programs_and_gives_the_traced_result(programs, monkeypatch):
    """A textured fit's programs (staging, the start grid, the outer solve, the analysis)
    are kept on disk; a process that has them (each `Program`'s memory cleared) traces
    nothing and fits exactly what the traced programs fit."""
    folder = dataset("textured", (16, 16))
    with jax.enable_x64(True):
        exact = [np.asarray(t) for t in dl.load_scene(folder / "scene.json").render()]
    scene = data_synth.neutral_scene(folder / "scene.json")

    def fit():
        for program in _fit_programs():
            program._compiled.clear()
        result = fitting.fit(scene, exact)
        return [np.asarray(t.texture.texels) for fields in result.textures.values()
                for t in fields.values()] + [
            np.asarray(result.materials["print"].shininess), result.std_errors["print"]]

    traced = fit()
    kept = sorted(programs.glob("*.bin"))
    for program in (*tex.PROGRAMS, fitting._solve._solve_jit):
        assert program._compiled and None not in program._compiled.values(), program.fn

    def no_export(*args, **kwargs):
        raise AssertionError("a kept program was traced again")

    monkeypatch.setattr(jax.export, "export", no_export)
    loaded = fit()
    assert sorted(programs.glob("*.bin")) == kept
    for a, b in zip(traced[:-1], loaded[:-1]):
        np.testing.assert_array_equal(a, b)
    assert traced[-1] == loaded[-1]


def _mappings() -> int:
    with open("/proc/self/maps") as maps:
        return sum(1 for _ in maps)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/maps")
def test_past_the_limit_compiled_programs_are_dropped():
    """Each compiled kernel keeps memory mappings of its own, and past `vm.max_map_count` a
    compile aborts the process: over the limit, `bound_compiled_code` (which every fit
    calls first) drops jax's compiled programs and `Program`s' own, and the mappings of 50
    compiled functions still referenced go; under it, nothing is dropped."""
    programs = [jax.jit(lambda x, k=k: jnp.sin(x) * k + k) for k in range(50)]
    before = _mappings()
    for program in programs:
        program(jnp.ones(3)).block_until_ready()
    compiled = _mappings()
    assert compiled > before + 100
    held = Program(lambda x: x)
    held._compiled["key"] = None
    assert not _cache.bound_compiled_code(10 * compiled)
    assert held._compiled
    assert _cache.bound_compiled_code(compiled // 2)
    assert not held._compiled
    assert _mappings() < compiled - 100
