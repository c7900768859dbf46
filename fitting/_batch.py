"""Scale out: many independent fits in one compiled SPMD solve (`fit_many`), and one fit's
pixels sharded over devices (`shard_problem`, `fit(..., devices=...)`).

`fit_many` stages each scene alone (`build_problem`), then pads it to a common shape so one
compiled solver serves them all: pixel counts up to a bucket size (a power of two, so a
catalogue compiles a handful of times rather than once per scene), lights and materials up to
the batch's largest. Padded pixels have zero weight, padded lights zero colour, padded
materials no pixels, so each padded problem has the same minimiser as the original. The batch
is laid out `(devices, per_device)` and split on its first axis over a `jax.sharding.Mesh`
(`Auto` axes: the default `Explicit` axes break optimistix's linear solves, LIBRARY_FACTS 9),
across hosts too once `jax.distributed.initialize()` has run; one program solves every
device's slice in place and then linearizes each solution for the analysis (standard errors,
identifiability), which runs per scene on the host.

`shard_problem` instead places every view's pixel rows with `NamedSharding(mesh,
P("pixels"))` and lets GSPMD partition the one solve: for one object seen in many views.
"""

import dataclasses
import functools
import math
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.sharding import AxisType, NamedSharding, PartitionSpec

import difflight as dl

from ._fit import (
    FitResult,
    Linearization,
    _default_tolerance,
    _on_host,
    check_options,
    finish,
    linearize,
)
from ._problem import (
    DEFAULT_FREE,
    FreeSet,
    Plan,
    Problem,
    ViewData,
    bucket,
    build_problem,
    initial_params,
    natural,
    residuals,
)
from ._varpro import multistart as better_start


def _pad(x, rows: int, columns: int | None = None):
    """`x` with zero rows (and columns) appended: in numpy, as an eager `jnp.pad` would
    compile once per array shape, i.e. per scene."""
    x = np.asarray(x)
    pad = [(0, rows - x.shape[0])] + [(0, 0)] * (x.ndim - 1)
    if columns is not None:
        pad[1] = (0, columns - x.shape[1])
    return jnp.asarray(np.pad(x, pad))


def _pad_view(view: ViewData, pixels: int, lights: int, plan: Plan, *,
              keep_segments: bool = False) -> ViewData:
    k = view.blend.shape[1]
    terms = jax.tree.map(lambda x: _pad(x, pixels * k, None if x.ndim == 1 else lights),
                         view.terms)
    return ViewData(
        terms=terms,
        blend=_pad(view.blend, pixels),
        target=_pad(view.target, pixels),
        sqrt_weight=_pad(view.sqrt_weight, pixels),  # zero weight: no residual
        light_colors=tuple(_pad(c, lights) for c in view.light_colors),
        global_ambient=view.global_ambient,
        light_in=tuple(_pad(x, pixels * k) for x in view.light_in),
        specular_in=_pad(view.specular_in, pixels * k),
        constant=_pad(view.constant, pixels * k),
        plan=plan,  # vmap needs one static plan: the bucket's union
        # vmap needs equal static fields; padding rows at the end leaves the slices valid.
        segments=view.segments if keep_segments else (),
    )


def _pad_problem(problem: Problem, pixels, lights, plans, materials: int, free_fields) -> Problem:
    views = tuple(_pad_view(*args) for args in zip(problem.views, pixels, lights, plans))
    extra = materials - problem.fixed.shininess.shape[0]
    fixed = jax.tree.map(lambda x: np.concatenate([x, np.repeat(np.asarray(x)[-1:], extra, 0)]),
                         problem.fixed)
    free = FreeSet(tuple((f, tuple(range(materials))) for f in free_fields))
    return Problem(views, fixed, free)


def pixel_mesh(devices=None) -> jax.sharding.Mesh:
    """A one-axis (`"pixels"`) mesh over `devices` (default: all), with `Auto` axes."""
    devices = jax.devices() if devices is None else list(devices)
    return jax.make_mesh((len(devices),), ("pixels",), axis_types=(AxisType.Auto,),
                         devices=devices)


def shard_problem(problem: Problem, mesh: jax.sharding.Mesh) -> Problem:
    """One fit's problem with every view's pixels split evenly over `mesh`'s devices.

    Each view is padded to a multiple of the device count with zero-weight pixels (no
    residual), its per-pixel and per-sample arrays are placed with
    `NamedSharding(mesh, P("pixels"))`, everything else is replicated. The solver then runs
    as one SPMD program (GSPMD partitions it; the reductions of `J^T J` cross devices).
    """
    count = mesh.devices.size
    rows = NamedSharding(mesh, PartitionSpec("pixels"))
    replicated = NamedSharding(mesh, PartitionSpec())
    views = []
    for view in problem.views:
        n, k = view.blend.shape
        padded = _pad_view(view, -(-n // count) * count, view.terms.factor.shape[1], view.plan,
                           keep_segments=True)
        padded = eqx.tree_at(
            lambda v: (v.terms, v.blend, v.target, v.sqrt_weight, v.light_in, v.specular_in,
                       v.constant),
            padded, replace_fn=lambda node: _global(node, rows),
        )
        views.append(eqx.tree_at(lambda v: (v.light_colors, v.global_ambient), padded,
                                 replace_fn=lambda node: _global(node, replicated)))
    return Problem(tuple(views), _global(problem.fixed, replicated), problem.free)


def _structure(problem: Problem):
    return tuple(v.blend.shape[1] for v in problem.views)


def _solve_one(y0, problem, solver, max_steps):
    sol = optx.least_squares(residuals, solver, y0, args=problem, max_steps=max_steps,
                             throw=False)
    return sol.value, sol.result, sol.stats["num_steps"]


@eqx.filter_jit
def _starts(problems, use_multistart: bool):
    """Each stacked problem's starting materials (after `multistart`, if asked) and its
    unconstrained start `y0`, one problem after another on one device (the multi-start's
    batched 4x4 solves, run from two CPU devices at once, could deadlock jaxlib 0.10)."""

    def one(problem):
        if use_multistart:
            problem = better_start(problem)
        return problem.fixed, initial_params(problem, None)

    return jax.lax.map(one, problems)


@eqx.filter_jit
def _solve_batch(y0, problems, solver, max_steps, sequential: bool):
    """Solve a `(devices, per_device)` batch: `vmap` over the leading (sharded) axis, which
    GSPMD splits one slice per device; within a device `lax.map` (`sequential`) or `vmap`."""

    def on_device(y0, problems):
        if sequential:
            return jax.lax.map(lambda a: _solve_one(*a, solver, max_steps), (y0, problems))
        return jax.vmap(_solve_one, in_axes=(0, 0, None, None))(y0, problems, solver,
                                                                 max_steps)

    y, result, steps = jax.vmap(on_device)(y0, problems)
    return y, result._value, steps


@eqx.filter_jit
def _linearize_batch(y, problems, columns):
    """Each solution's physical values and `Linearization`, laid out as in `_solve_batch`;
    within a device one problem after another (`lax.map`: one Jacobian in memory at a time)."""

    def one(args):
        y, problem, columns = args
        theta = natural(y)
        return theta, linearize(theta, problem, columns)

    return jax.vmap(lambda *args: jax.lax.map(one, args))(y, problems, columns)


def _column_order(problem: Problem, padded: FreeSet, materials: int) -> np.ndarray:
    """Columns of the Jacobian of `problem` padded (free set `padded`, `materials`
    materials) that give `problem`'s own, in its order, followed by the rest (zero columns of
    materials `problem` leaves fixed, or padding)."""
    width = lambda field: 1 if field == "shininess" else 3
    offsets, offset = {}, 0
    for field in sorted(dict(padded.materials)):  # `ravel_pytree`'s order
        offsets[field] = offset
        offset += materials * width(field)
    wanted = [offsets[field] + i * width(field) + c
              for field, indices in sorted(problem.free.materials)
              for i in indices for c in range(width(field))]
    rest = sorted(set(range(offset)) - set(wanted))
    return np.asarray(wanted + rest, np.int32)


def _message(code) -> str:
    """optimistix's message for a result code that came back from the batch as a plain
    integer (the batch's outputs are gathered to numpy)."""
    item = eqx.tree_at(lambda r: r._value, optx.RESULTS.successful, jnp.asarray(code))
    return optx.RESULTS[item]


def _global(tree, sharding: NamedSharding):
    """Arrays that every process holds whole, as global arrays with `sharding`: each process
    fills only its own devices' shards, so the same call serves one process or many
    (`jax.distributed`)."""
    def one(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(one, tree)


def batch_mesh(devices=None) -> jax.sharding.Mesh:
    """A one-axis (`"batch"`) mesh over `devices` (default: all, across hosts when
    `jax.distributed.initialize()` has been called), with `Auto` axes."""
    devices = jax.devices() if devices is None else list(devices)
    return jax.make_mesh((len(devices),), ("batch",), axis_types=(AxisType.Auto,),
                         devices=devices)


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
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 256,
    dtype: str = "float64",
    multistart: bool = True,
    devices=None,
) -> tuple[list[FitResult], BatchTiming]:
    """Fit many independent scenes at once with Levenberg-Marquardt.

    **Arguments:**

    - `scenes`: the scenes (starting guesses in their materials).
    - `targets`: per scene, one target per view (default: the views' `target` files).
    - `free`: keyword only; material fields freed in every material of every scene.
    - `rtol`, `atol`, `max_steps`, `dtype`, `multistart`: keyword only; as in `fit`.
    - `devices`: keyword only; the devices to shard the batch over (default: all of them,
      on every host once `jax.distributed.initialize()` has run; then every process calls
      `fit_many` with the same scenes and gets every result).

    **Returns:** `(results, timing)`: one `FitResult` per scene, in order (its `seconds` is the
    batch's run time divided by the batch size), and a `BatchTiming`.
    """
    check_options(dtype=dtype, max_steps=max_steps, rtol=rtol, atol=atol)
    if not scenes:
        return [], BatchTiming(0.0, 0.0, 0)
    targets = [[v.target for v in s.views] for s in scenes] if targets is None else targets
    if len(targets) != len(scenes):
        raise dl.InputError(f"targets: {len(targets)} given for {len(scenes)} scenes")
    rtol = _default_tolerance(dtype) if rtol is None else rtol
    atol = _default_tolerance(dtype) if atol is None else atol
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    mesh = batch_mesh(devices)
    results: list[FitResult | None] = [None] * len(scenes)
    compile_total = run_total = analysis_total = start_total = 0.0
    with jax.enable_x64(dtype == "float64"):
        start = time.perf_counter()
        loaded = [[dl.read_image(t) if isinstance(t, str) or hasattr(t, "__fspath__") else t
                   for t in ts] for ts in targets]
        problems = [build_problem(s, t, free=free) for s, t in zip(scenes, loaded)]
        staging_total = time.perf_counter() - start
        groups: dict = {}
        for i, p in enumerate(problems):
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
            columns = [_column_order(problems[i], padded[0].free, materials) for i in members]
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
            fixed, y0 = jax.tree.map(np.asarray, _starts(
                jax.device_put(stacked, jax.local_devices()[0]), multistart))
            start_total += time.perf_counter() - start
            stacked = eqx.tree_at(lambda p: p.fixed, stacked, fixed)
            by_device = lambda x: x.reshape(device_count, per_device, *x.shape[1:])
            y0, stacked, cols = _global(
                jax.tree.map(by_device, (y0, stacked, np.stack(columns))),
                NamedSharding(mesh, PartitionSpec("batch")))
            sequential = mesh.devices.flat[0].platform == "cpu"
            start = time.perf_counter()
            compiled = _solve_batch.lower(y0, stacked, solver, max_steps, sequential).compile()
            compile_total += time.perf_counter() - start
            start = time.perf_counter()
            y, result, steps = jax.block_until_ready(
                compiled(y0, stacked, solver, max_steps, sequential))
            seconds = time.perf_counter() - start
            run_total += seconds
            start = time.perf_counter()
            with jax.enable_x64(True):  # the analysis runs in float64 (see `finish`)
                analysed = _linearize_batch(y, stacked, cols)
            flat = lambda x: _on_host(x).reshape(device_count * per_device, *x.shape[2:])
            result, steps, (theta, lin) = jax.tree.map(flat, (result, steps, analysed))
            for row, i in enumerate(members):
                problem = problems[i]
                p = len(problem.free.names(scenes[i].material_names))  # its own columns
                results[i] = finish(
                    scenes[i], problem,
                    {f: theta[f][row][np.asarray(ix)] for f, ix in problem.free.materials},
                    result=_message(result[row]),
                    iterations=int(steps[row]), solver_name="lm (batched)",
                    seconds=seconds / count, compile_seconds=0.0, dtype=dtype,
                    noise_sigma=None, history=[], targets=loaded[i],
                    linearization=Linearization(np.asarray(lin.rss[row]),
                                                lin.factor[row][:p, :p],
                                                np.asarray(lin.finite[row])),
                )
            analysis_total += time.perf_counter() - start
    return results, BatchTiming(compile_total, run_total, len(groups), staging_total,
                                start_total, analysis_total)
