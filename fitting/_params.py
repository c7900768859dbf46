"""The free parameters of a fit: which entries are free, their one order, and the maps between
the solver's unconstrained vector `y`, physical values `theta` and the materials.

Both `y` and `theta` are flat `(P,)` arrays in the order of `FreeSet.slots`: blocks in
alphabetical order of their names (`BLOCKS`), within a block the free materials (or the free
light colours) in index order, each colour as r, g, b. `FreeSet.names` labels the same slots,
so a Jacobian's columns, standard errors and the result's names always line up.
"""

import dataclasses
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

import difflight as dl


MATERIAL_FIELDS = ("ambient", "diffuse", "specular", "emission", "shininess")
LIGHT_FIELDS = ("ambient", "diffuse", "specular")
DEFAULT_FREE = ("ambient", "diffuse", "specular", "shininess")
BLOCKS = ("ambient", "diffuse", "emission", "lights", "shininess", "specular")
# Below this a start would sit on the kink of |y| (colours) or at log 0 (shininess).
_START_FLOOR = 1e-3
# Only trial steps reach it: exp of a huge log-shininess overflows to inf, and inf * log(1) is
# NaN at a mirror-aligned pixel. e^25 = 7e10 is far past any real lobe.
LOG_SHININESS_LIMIT = 25.0


@dataclasses.dataclass(frozen=True)
class FreeSet:
    """Which parameters a fit moves.

    - `materials`: per material field, the indices of the materials whose field is free.
    - `lights`: the free light colours, as `(view, light, field)`.
    """

    materials: tuple[tuple[str, tuple[int, ...]], ...]
    lights: tuple[tuple[int, int, str], ...] = ()

    def _rows(self) -> dict[str, int]:
        """Rows per non-empty block, in `BLOCKS` order."""
        rows = {field: len(indices) for field, indices in self.materials}
        if self.lights:
            rows["lights"] = len(self.lights)
        return {block: rows[block] for block in BLOCKS if block in rows}

    def slots(self) -> list[tuple[str, int, int]]:
        """Every free scalar as `(block, owner, channel)`, in the order of `y`: `owner` is the
        material index (or the row of `lights`), `channel` 0-2 (`-1` for shininess)."""
        owners = dict(self.materials) | {"lights": tuple(range(len(self.lights)))}
        return [
            (block, owner, channel)
            for block in self._rows()
            for owner in owners[block]
            for channel in ((-1,) if block == "shininess" else (0, 1, 2))
        ]

    def kinds(self) -> tuple[list[tuple[str, int]], list[int]]:
        """The kinds of parameter `(block, channel)` in order of first appearance
        (`diffuse[r]` of every material is one kind), and each slot's kind: a material holds
        at most one slot of each kind, which makes the per-material Jacobian blocks one
        product per kind (`BlockNormal`, the separable linearization)."""
        slots = self.slots()
        kinds = list(dict.fromkeys((block, channel) for block, _, channel in slots))
        return kinds, [kinds.index((block, channel)) for block, _, channel in slots]

    @property
    def size(self) -> int:
        return len(self.slots())

    def names(self, material_names: Sequence[str]) -> list[str]:
        """Labels of the slots: `clay.diffuse[g]`, `clay.shininess`,
        `views[0].lights[1].diffuse[r]`."""
        out = []
        for block, owner, channel in self.slots():
            if block == "lights":
                v, l, field = self.lights[owner]
                out.append(f"views[{v}].lights[{l}].{field}[{'rgb'[channel]}]")
            elif block == "shininess":
                out.append(f"{material_names[owner]}.shininess")
            else:
                out.append(f"{material_names[owner]}.{block}[{'rgb'[channel]}]")
        return out

    def split(self, flat: Float[Array, " P"]) -> dict[str, Array]:
        """`y` or `theta` cut into its blocks: `(rows, 3)` colours, `(rows,)` shininess."""
        blocks, offset = {}, 0
        for block, rows in self._rows().items():
            width = 1 if block == "shininess" else 3
            part = flat[offset:offset + rows * width]
            blocks[block] = part if block == "shininess" else part.reshape(rows, 3)
            offset += rows * width
        return blocks

    def join(self, blocks: Mapping[str, Array]) -> Float[Array, " P"]:
        """The inverse of `split`."""
        parts = [jnp.ravel(blocks[block]) for block in self._rows()]
        return jnp.concatenate(parts) if parts else jnp.zeros((0,))

    def physical(self, y: Float[Array, " P"]) -> Float[Array, " P"]:
        """Unconstrained `y` to physical `theta`: colours `|y|` (>= 0), shininess `exp(y)`.

        `|y|` keeps unit slope, so no gradient shrinks near the solution as with a sigmoid or
        softplus (or `y^2` near 0: that made multi_light take 377 LM steps instead of 16). Its
        kink at 0 slows LM only along an undetermined direction (emission against ambient from
        one image), where the fit then reports the step limit rather than a wrong answer.
        """
        return self.join({
            block: shininess_of(part) if block == "shininess" else jnp.abs(part)
            for block, part in self.split(y).items()
        })

    def unconstrained(self, theta: Float[Array, " P"]) -> Float[Array, " P"]:
        """A start `y` for physical values `theta` (floored at 1e-3, off the kink of `|y|`)."""
        return self.join({
            block: jnp.log(jnp.maximum(part, _START_FLOOR)) if block == "shininess"
            else jnp.maximum(part, _START_FLOOR)
            for block, part in self.split(theta).items()
        })

    def values(self, materials: dl.Material, light_colors) -> Float[Array, " P"]:
        """The current physical values of the free entries of `materials` (a stack) and of
        `light_colors` (per view: ambient, diffuse, specular `(L, 3)` arrays)."""
        blocks = {field: getattr(materials, field)[jnp.asarray(indices)]
                  for field, indices in self.materials}
        if self.lights:
            blocks["lights"] = jnp.stack([light_colors[v][LIGHT_FIELDS.index(field)][l]
                                          for v, l, field in self.lights])
        return self.join(blocks)

    def assemble(self, materials: dl.Material, light_colors,
                 theta: Float[Array, " P"]) -> tuple[dl.Material, tuple]:
        """`materials` and per-view `light_colors` with the free entries set to `theta`."""
        blocks = self.split(theta)
        fields = [field for field, _ in self.materials]
        values = [getattr(materials, field).at[jnp.asarray(indices)].set(blocks[field])
                  for field, indices in self.materials]
        # tree_at swaps leaves without re-running `Material.__check_init__` (values may be
        # tracers).
        materials = eqx.tree_at(lambda m: [getattr(m, f) for f in fields], materials, values)
        colors = [list(c) for c in light_colors]
        for row, (v, l, field) in enumerate(self.lights):
            k = LIGHT_FIELDS.index(field)
            colors[v][k] = colors[v][k].at[l].set(blocks["lights"][row])
        return materials, tuple(tuple(c) for c in colors)


def shininess_of(log_shininess: Float[Array, " S"]) -> Float[Array, " S"]:
    """Shininess from its unconstrained log (the shininess block of `FreeSet.physical`)."""
    return jnp.exp(jnp.clip(log_shininess, -LOG_SHININESS_LIMIT, LOG_SHININESS_LIMIT))


def resolve_free(
    free: Sequence[str] | Mapping[str, Sequence[str]],
    material_names: Sequence[str],
    *,
    free_lights: Sequence[str] = (),
    light_counts: Sequence[int] = (),
    used: Sequence[int] | None = None,
) -> FreeSet:
    """Turn a user's free set into a `FreeSet`.

    `free` is a list of material fields freed for every material, or a mapping from material
    name to its free fields. Materials no pixel shows (`used`) are left fixed.
    """
    if isinstance(free, str):
        raise dl.InputError("free: must be a list of fields, e.g. ['diffuse', 'shininess']")
    if isinstance(free, Mapping):
        per_material = {}
        for name, fields in free.items():
            if name not in material_names:
                raise dl.InputError(f"free: unknown material '{name}'")
            per_material[name] = tuple(fields)
    else:
        per_material = {name: tuple(free) for name in material_names}
    for fields in per_material.values():
        for field in fields:
            if field not in MATERIAL_FIELDS:
                raise dl.InputError(
                    f"free: unknown material field '{field}' (choose from "
                    f"{', '.join(MATERIAL_FIELDS)})"
                )
    for field in free_lights:
        if field not in LIGHT_FIELDS:
            choices = ", ".join(LIGHT_FIELDS)
            raise dl.InputError(
                f"free_lights: unknown light field '{field}' (choose from {choices})"
            )
    used = set(range(len(material_names))) if used is None else set(used)
    materials = tuple(
        (
            field,
            tuple(
                i for i, name in enumerate(material_names)
                if field in per_material.get(name, ()) and i in used
            ),
        )
        for field in MATERIAL_FIELDS
    )
    lights = tuple(
        (v, l, field)
        for v, count in enumerate(light_counts)
        for l in range(count)
        for field in LIGHT_FIELDS
        if field in free_lights
    )
    return FreeSet(tuple((f, ix) for f, ix in materials if ix), lights)
