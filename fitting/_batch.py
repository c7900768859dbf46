"""Scale out: many independent fits in one compiled SPMD solve (`fit_many`).

A scene with textures has as many unknowns as texels and is solved per texel in closed form
(`fitting._texels`): such scenes do not batch and are fitted one after another by `fit`.

`fit_many` stages each scene alone (`build_problem`), then pads it to a common shape so one
compiled solver serves them all: pixel counts up to a bucket size (a power of two, so a
catalogue compiles a handful of times rather than once per scene), lights and materials up to
the batch's largest. Padded pixels have zero weight, padded lights zero colour, padded
materials no pixels, so each padded problem has the same minimiser as the original. The batch
is laid out `(devices, per_device)` and split on its first axis over a one-axis device mesh,
across hosts too once `jax.distributed.initialize()` has run; one program solves every
device's slice in place and then linearizes each solution for the analysis (standard errors,
identifiability), which runs per scene on the host.
"""

import dataclasses
import functools
import math
import time
from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

import difflight as dl

from ._analysis import FitResult, Linearization, analyse, linearize
from ._cache import Program, bound_compiled_code, use_compilation_cache
from ._fit import fit, read_targets, resolve_solver
from ._params import DEFAULT_FREE, FreeSet
from ._problem import Plan, Problem, Report, bucket, build_problem
from ._shard import device_mesh, on_host, pad_view, place
from ._solve import Joint, compile_and_run, solve_problem
from ._solvers import Solver, check_options
from ._varpro import multistart as best_start, use_multistart


def _pad_problem(problem: Problem, pixels, lights, plans, materials: int, free_fields) -> Problem:
    views = tuple(pad_view(*args) for args in zip(problem.views, pixels, lights, plans))
    extra = materials - problem.fixed.shininess.shape[0]
    fixed = jax.tree.map(lambda x: np.concatenate([x, np.repeat(np.asarray(x)[-1:], extra, 0)]),
                         problem.fixed)
    free = FreeSet(tuple((f, tuple(range(materials))) for f in free_fields))
    return Problem(views, fixed, free)


def _structure(problem: Problem):
    return tuple((v.blend.shape[1], v.plan.clamp, v.plan.separate) for v in problem.views)


@Program
def _starts(problems, started: bool):
    """Each stacked problem's unconstrained start `y0` (after `multistart`, if asked), one
    problem after another on one device (the multi-start's batched 4x4 solves, run from two
    CPU devices at once, could deadlock jaxlib 0.10)."""
    return jax.lax.map(lambda p: best_start(p) if started else p.start(), problems)


@Program
def _solve_batch(y0, problems, solver, max_steps, sequential: bool):
    """Solve a `(devices, per_device)` batch: `vmap` over the leading (sharded) axis, which
    GSPMD splits one slice per device; within a device `lax.map` (`sequential`) or `vmap`."""
    one = lambda y0, problem: solve_problem(Joint(), solver, y0, problem, max_steps)[:3]

    def on_device(y0, problems):
        if sequential:
            return jax.lax.map(lambda a: one(*a), (y0, problems))
        return jax.vmap(one)(y0, problems)

    return jax.vmap(on_device)(y0, problems)


@Program
def _linearize_batch(theta, problems, columns):
    """Each solution's `Linearization`, laid out as in `_solve_batch`; within a device one
    problem after another (`lax.map`: one Jacobian in memory at a time)."""
    return jax.vmap(lambda *args: jax.lax.map(lambda a: linearize(*a), args))(
        theta, problems, columns)


def _column_order(own: FreeSet, padded: FreeSet) -> np.ndarray:
    """Columns of the padded problem's Jacobian (free set `padded`) that give `own`'s, in
    its order, followed by the rest (zero columns of materials `own` leaves fixed, or
    padding)."""
    position = {slot: i for i, slot in enumerate(padded.slots())}
    wanted = [position[slot] for slot in own.slots()]
    rest = sorted(set(range(len(position))) - set(wanted))
    return np.asarray(wanted + rest, np.int32)


@dataclasses.dataclass(frozen=True)
class BatchTiming:
    """Where `fit_many`'s time went: solver compiles, solves (all groups), the number of
    groups compiled, staging (reading targets, rasterizing, `build_problem`), the starts (the
    multi-start) and the analysis (Jacobians at the solutions, standard errors,
    identifiability); the last three with their compiles."""

    compile_seconds: float
    seconds: float
    groups: int
    staging_seconds: float = 0.0
    start_seconds: float = 0.0
    analysis_seconds: float = 0.0


def fit_many(
    scenes: Sequence[dl.Scene],
    targets: Sequence[Sequence] | None = None,
    *,
    free: Sequence[str] = DEFAULT_FREE,
    solver: str | Solver = "lm",
    max_steps: int | None = None,
    dtype: str = "float64",
    multistart: bool | None = None,
    devices=None,
    max_memory: int | str | None = None,
) -> tuple[list[FitResult], BatchTiming]:
    """Fit many independent scenes at once (a joint solve of each).

    **Arguments:**

    - `scenes`: the scenes (starting guesses in their materials).
    - `targets`: per scene, one target per view (default: the views' `target` files).
    - `free`: keyword only; material fields freed in every material of every scene.
    - `solver`, `max_steps`, `dtype`, `multistart`: keyword only; as in `fit`.
    - `devices`: keyword only; the devices to shard the batch over (default: all of them,
      on every host once `jax.distributed.initialize()` has run; then every process calls
      `fit_many` with the same scenes and gets every result).
    - `max_memory`: keyword only; as in `fit`, for the whole batch: every scene's staged
      problem counts against one limit (a scene with textures, fitted alone before the
      batch, against the whole limit).

    A scene with textures is fitted by `fit` (its texels in closed form, in float64), one
    after another before the batch; its result's `solver` says so.

    **Returns:** `(results, timing)`: one `FitResult` per scene, in order (its `seconds` is the
    batch's run time divided by the batch size), and a `BatchTiming`.
    """
    check_options(dtype=dtype, max_steps=max_steps)
    options = dict(free=free, solver=solver, max_steps=max_steps, dtype=dtype,
                   multistart=multistart, max_memory=max_memory)
    solver, label, max_steps = resolve_solver(solver, dtype=dtype, max_steps=max_steps)
    if not scenes:
        return [], BatchTiming(0.0, 0.0, 0)
    targets = [None] * len(scenes) if targets is None else targets
    if len(targets) != len(scenes):
        raise dl.InputError(f"targets: {len(targets)} given for {len(scenes)} scenes")
    use_compilation_cache()
    bound_compiled_code()
    mesh = device_mesh("batch", devices=devices)
    results: list[FitResult | None] = [None] * len(scenes)
    compile_total = run_total = analysis_total = start_total = staging_total = 0.0
    plain = []
    for i, (scene, target) in enumerate(zip(scenes, targets)):
        if not len(scene.textures):
            plain.append(i)
            continue
        try:
            result = fit(scene, target, **options)
        except dl.InputError as e:
            raise dl.InputError(f"scenes[{i}]: {e}") from None
        results[i] = dataclasses.replace(result, solver=f"{result.solver} (textured, alone)")
        seconds = result.timings
        staging_total += seconds.get("staging", 0.0) + seconds.get("geometry", 0.0)
        run_total += seconds.get("solve", 0.0)
        analysis_total += seconds.get("analysis", 0.0)
    with jax.enable_x64(dtype == "float64"):
        start = time.perf_counter()
        loaded = {i: read_targets(scenes[i], targets[i], max_memory) for i in plain}
        budget = dl.limits.Budget(max_memory)
        reports = {i: Report() for i in plain}
        problems = {i: build_problem(scenes[i], loaded[i], free=free, budget=budget,
                                     report=reports[i]) for i in plain}
        staging_total += time.perf_counter() - start
        groups: dict = {}
        for i, p in problems.items():
            key = (_structure(p), tuple(bucket(v.blend.shape[0]) for v in p.views))
            groups.setdefault(key, []).append(i)
        for (_, pixels), members in groups.items():
            lights = [max(problems[i].views[v].terms.factor.shape[1] for i in members)
                      for v in range(len(pixels))]
            plans = [functools.reduce(Plan.union, [problems[i].views[v].plan for i in members])
                     for v in range(len(pixels))]
            materials = max(problems[i].fixed.shininess.shape[0] for i in members)
            padded = [_pad_problem(problems[i], pixels, lights, plans, materials, free)
                      for i in members]
            started = use_multistart(padded[0], multistart)
            columns = [_column_order(problems[i].free, padded[0].free) for i in members]
            # The fits are independent: the batch is laid out `(devices, per_device)` and
            # sharded on its first axis, so the one SPMD program solves each device's slice
            # there, communicating only to decide when every slice is done. Within a device,
            # CPUs solve one problem after another: it is ~2x faster there than `vmap` (each
            # fit stops at its own step count), and batched LAPACK calls (the QR in LM's linear
            # solve) from two CPU devices at once deadlock jaxlib 0.10's thread pool.
            device_count = mesh.devices.size
            count = len(padded)
            per_device = math.ceil(count / device_count)
            padded += [padded[-1]] * (per_device * device_count - count)
            columns += [columns[-1]] * (per_device * device_count - count)
            # numpy stacking: no compile per shape.
            stacked = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *padded)
            start = time.perf_counter()
            y0 = np.asarray(_starts(jax.device_put(stacked, jax.local_devices()[0]),
                                    started))
            start_total += time.perf_counter() - start
            by_device = lambda x: x.reshape(device_count, per_device, *x.shape[1:])
            y0, stacked, cols = place(
                jax.tree.map(by_device, (y0, stacked, np.stack(columns))),
                NamedSharding(mesh, PartitionSpec("batch")))
            sequential = mesh.devices.flat[0].platform == "cpu"
            (theta, result, steps), compile_seconds, seconds = compile_and_run(
                _solve_batch, y0, stacked, solver, max_steps, sequential)
            compile_total += compile_seconds
            run_total += seconds
            start = time.perf_counter()
            with jax.enable_x64(True):  # the analysis runs in float64 (see `linearize`)
                lin = _linearize_batch(theta, stacked, cols)
            flat = lambda x: on_host(x).reshape(device_count * per_device, *x.shape[2:])
            theta, result, steps, lin = jax.tree.map(flat, (theta, result, steps, lin))
            for row, i in enumerate(members):
                problem = problems[i]
                own = columns[row][:problem.free.size]
                count_materials = problem.fixed.shininess.shape[0]
                results[i] = analyse(
                    scenes[i], problem, theta[row][own],
                    result=jax.tree.map(lambda x: np.asarray(x[row]), result),  # 0-d, as optx reads
                    iterations=int(steps[row]), solver_name=f"{label} (batched)",
                    seconds=seconds / count, compile_seconds=0.0, dtype=dtype,
                    noise_sigma=None, targets=loaded[i], report=reports[i],
                    linearization=Linearization(
                        jax.tree.map(lambda x: x[row][:count_materials], lin.materials),
                        np.asarray(lin.rss[row]), lin.factor[row][:len(own), :len(own)],
                        lin.gradient[row][:len(own)], np.asarray(lin.finite[row])),
                )
            analysis_total += time.perf_counter() - start
    return results, BatchTiming(compile_total, run_total, len(groups), staging_total,
                                start_total, analysis_total)
