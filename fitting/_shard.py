"""Placing staged problems on devices: padding to shared shapes, meshes, global arrays.

`fit(..., devices=...)` splits one problem's pixels over a mesh (`shard_problem`); `fit_many`
pads many problems to one shape and splits the batch. Both build global arrays process by
process (`place`), so the same code serves one process or many (`jax.distributed`), and
bring results back whole with `on_host`.
"""

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import AxisType, NamedSharding, PartitionSpec

from ._problem import Plan, Problem, ViewData


def device_mesh(axis: str, *, devices=None) -> jax.sharding.Mesh:
    """A one-axis mesh named `axis` over `devices` (default: all of them, on every host once
    `jax.distributed.initialize()` has run).

    Its axis is `Auto`: jax 0.10's default `Explicit` axes make optimistix's linear solves
    fail (a `ShardingTypeError` inside lineax's `mv`).
    """
    devices = jax.devices() if devices is None else list(devices)
    return jax.make_mesh((len(devices),), (axis,), axis_types=(AxisType.Auto,),
                         devices=devices)


def place(tree, sharding: NamedSharding):
    """Arrays that every process holds whole, as global arrays with `sharding`: each process
    fills only its own devices' shards."""
    def one(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(one, tree)


def on_host(x) -> np.ndarray:
    """An array, whole, in numpy: gathered from every process when it is split over hosts."""
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def _pad(x, rows: int, columns: int | None = None):
    """`x` with zero rows (and columns) appended: in numpy, as an eager `jnp.pad` would
    compile once per array shape, i.e. per scene."""
    x = np.asarray(x)
    pad = [(0, rows - x.shape[0])] + [(0, 0)] * (x.ndim - 1)
    if columns is not None:
        pad[1] = (0, columns - x.shape[1])
    return jnp.asarray(np.pad(x, pad))


def pad_view(view: ViewData, pixels: int, lights: int, plan: Plan) -> ViewData:
    """`view` padded to `pixels` pixels and `lights` lights, computing `plan`.

    Padded pixels have zero weight (no residual) and padded lights zero colour, so the padded
    view has the residual of the original. A batch needs one static plan: the union of its
    members'.
    """
    k = view.blend.shape[1]
    terms = jax.tree.map(lambda x: _pad(x, pixels * k, None if x.ndim == 1 else lights),
                         view.terms)
    return ViewData(
        terms=terms,
        blend=_pad(view.blend, pixels),
        target=_pad(view.target, pixels),
        sqrt_weight=_pad(view.sqrt_weight, pixels),
        light_colors=tuple(_pad(c, lights) for c in view.light_colors),
        global_ambient=view.global_ambient,
        light_in=tuple(_pad(x, pixels * k) for x in view.light_in),
        specular_in=_pad(view.specular_in, pixels * k),
        constant=_pad(view.constant, pixels * k),
        plan=plan,
    )


def shard_problem(problem: Problem, mesh: jax.sharding.Mesh) -> Problem:
    """One fit's problem with every view's pixels split evenly over `mesh`'s one axis.

    Each view is padded to a multiple of the device count with zero-weight pixels, its
    per-pixel and per-sample arrays are placed with `NamedSharding(mesh, P(axis))`, everything
    else is replicated. The solver then runs as one SPMD program (GSPMD partitions it; the
    reductions of `J^T J` cross devices).
    """
    count = mesh.devices.size
    rows = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))
    replicated = NamedSharding(mesh, PartitionSpec())
    views = []
    for view in problem.views:
        n = view.blend.shape[0]
        padded = pad_view(view, -(-n // count) * count, view.terms.factor.shape[1], view.plan)
        per_pixel = (padded.terms, padded.blend, padded.target, padded.sqrt_weight,
                     padded.light_in, padded.specular_in, padded.constant)
        terms, blend, target, sqrt_weight, light_in, specular_in, constant = place(
            per_pixel, rows)
        light_colors, global_ambient = place((padded.light_colors, padded.global_ambient),
                                             replicated)
        views.append(ViewData(
            terms=terms, blend=blend, target=target, sqrt_weight=sqrt_weight,
            light_colors=light_colors, global_ambient=global_ambient, light_in=light_in,
            specular_in=specular_in, constant=constant, plan=padded.plan,
        ))
    return Problem(tuple(views), place(problem.fixed, replicated), problem.free)
