"""Writing a dataset folder: scene.json, the targets rendered from it, and the ground truth."""

import copy
import dataclasses
import json
import os
import re
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path, PurePosixPath

import jax
import jax.numpy as jnp
import numpy as np

import difflight as dl

from ._capture import Capture
from ._presets import preset_capture, preset_files, preset_scene
from ._random import add_textures, random_scene, scene_seed


def _check_seed(seed: int, where: str) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"`{where}(seed=...)` must be an integer >= 0, got {seed!r}.")
    return int(seed)


def _check_relative(name: str) -> PurePosixPath:
    path = PurePosixPath(name)
    if path.is_absolute() or not path.parts or ".." in path.parts:
        raise ValueError(
            f"`write_dataset(extra_files=...)` names must be relative paths inside the folder, "
            f"got {name!r}."
        )
    return path


def _float32_tidy(value: float) -> float:
    # Parsed materials are float32 unless JAX runs in x64 mode, so 0.7 comes back as
    # 0.699999988...; the shortest float32 repr gives back the number the scene file holds.
    single = np.float32(value)
    return float(str(single)) if float(single) == value else value


def _truth_materials(scene: dl.Scene, written: dict) -> dict:
    """The true materials in scene-file form; a textured field as the scene file gives it
    (`{"texture": FILE, ...}`, the file beside `truth.json`)."""
    out = {}
    for name, material in zip(scene.material_names, dl.unstack_materials(scene.materials)):
        d = dl.material_to_dict(material)
        out[name] = {
            k: [_float32_tidy(x) for x in v] if isinstance(v, list) else _float32_tidy(v)
            for k, v in d.items()
        }
        for field, value in written["materials"][name].items():
            if isinstance(value, dict):
                out[name][field] = value
    return out


_NUMBER_LIST = re.compile(r"\[\s+([-+0-9.eE,\s]+?)\s+\]")


def dumps(value) -> str:
    """JSON with 2-space indentation and lists of numbers on one line (`[0.1, 0.2, 0.3]`)."""
    text = json.dumps(value, indent=2)
    # The items keep their commas, so rejoining the whitespace-split group with spaces works.
    return _NUMBER_LIST.sub(lambda m: "[" + " ".join(m.group(1).split()) + "]", text)


def _write_text(path: Path, text: str | bytes) -> None:
    # Written to a temporary name first and renamed, as write_image does, so that a crash never
    # leaves a half-written scene next to complete targets.
    tmp = path.with_name(f".{path.name}.tmp")
    if isinstance(text, bytes):
        tmp.write_bytes(text)
    else:
        tmp.write_text(text)
    os.replace(tmp, path)


def write_dataset(
    scene: dict,
    out_dir: str | os.PathLike,
    *,
    capture: Capture = Capture(),
    seed: int = 0,
    preset: str | None = None,
    extra_files: Mapping[str, str | bytes | np.ndarray] | None = None,
    info: Mapping | None = None,
) -> Path:
    """Write one synthetic fitting problem: scene, targets and ground truth, into `out_dir`.

    The folder receives:

    - the `extra_files` (mesh files the scene references by relative path);
    - `scene.json`: `scene` with `views` naming each target (`"target": "view0.exr"`, ...; a
        scene without `views` gets one view);
    - `view<i>.exr`: linear float32 target of view `i`, `capture.apply(render, seed=(seed, i))`
        of the rendering of the **written** `scene.json` (`difflight.load_scene(...).render()`),
        so rendering `scene.json` again reproduces a noise-free target exactly; the header holds
        `difflight:truth` (the truth JSON) and the capture settings (`noise_sigma`, `photons`,
        `exposure`, `clip`, `bits`, `clipped`, `seed`, `preset`, `view`; `clip_level` = `"1.0"`
        when clipped);
    - `view<i>.png`: an 8-bit sRGB preview of the target;
    - `truth.json`: the true materials (scene-file form, `difflight.material_to_dict`), the
        preset, the seed, the capture settings, per-view file names and clipped-pixel counts,
        and `info`.

    **Arguments:**

    - `scene`: a scene file's JSON dict (not modified).
    - `out_dir`: the folder; created if missing, files in it are overwritten.
    - `capture`: the `Capture` applied to every view. Keyword only argument.
    - `seed`: integer `>= 0` seeding the noise; view `i` uses `(seed, i)`. Keyword only
        argument.
    - `preset`: the preset name recorded in the truth, or `None`. Keyword only argument.
    - `extra_files`: relative file name -> contents (text or bytes, or a linear `(H, W, 3)`
        array written as an image: a texture), written before the scene. Keyword only
        argument.
    - `info`: extra JSON-serialisable entries for `truth.json`. Keyword only argument.

    **Returns:**

    The folder's `Path`.

    **Raises:**

    `difflight.InputError` if the scene does not load (naming `scene.json` and the field);
    `ValueError` for a bad `seed` or file name.
    """
    seed = _check_seed(seed, "write_dataset")
    out = Path(out_dir)
    before = set(out.rglob("*")) if out.exists() else None
    try:
        return _write_dataset(scene, out, capture, seed, preset, extra_files, info)
    except dl.InputError:
        # A refused scene (a bad field, too large for the memory limit) leaves nothing new.
        if before is None:
            shutil.rmtree(out, ignore_errors=True)
        else:
            for path in sorted(set(out.rglob("*")) - before, reverse=True):
                path.rmdir() if path.is_dir() else path.unlink()
        raise


def _write_dataset(scene, out: Path, capture, seed, preset, extra_files, info) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    for name, contents in (extra_files or {}).items():
        path = out / _check_relative(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(contents, np.ndarray):  # a texture: linear RGB
            dl.write_image(path, contents)
        else:
            _write_text(path, contents)

    scene = copy.deepcopy(scene)
    views = scene.setdefault("views", [{}])
    if not isinstance(views, list) or not views:
        raise dl.InputError("scene: views: must be a non-empty list")
    for i, view in enumerate(views):
        if not isinstance(view, dict):
            raise dl.InputError(f"scene: views[{i}]: must be an object")
        view["target"] = f"view{i}.exr"
    _write_text(out / "scene.json", dumps(scene) + "\n")

    loaded = dl.load_scene(out / "scene.json")
    targets = [
        capture.apply(image, seed=(seed, i)) for i, image in enumerate(loaded.render())
    ]

    view_info = [
        {
            "target": f"view{i}.exr",
            "preview": f"view{i}.png",
            "clipped_pixels": int(np.any(t >= 1.0, axis=-1).sum()) if capture.clipped else 0,
        }
        for i, t in enumerate(targets)
    ]
    truth = {
        "version": 1,
        "generator": f"data_synth (difflight {dl.__version__})",
        "preset": preset,
        "seed": seed,
        "capture": capture.to_dict(),
        "clipped": capture.clipped,
        "clip_level": 1.0 if capture.clipped else None,
        "materials": _truth_materials(loaded, scene),
        "views": view_info,
        **dict(info or {}),
    }
    header = {
        "truth": json.dumps(truth),
        "preset": "" if preset is None else preset,
        "seed": str(seed),
        "noise_sigma": repr(float(capture.noise_sigma)),
        "photons": "none" if capture.photons is None else repr(float(capture.photons)),
        "exposure": repr(float(capture.exposure)),
        "clip": "true" if capture.clip else "false",
        "bits": "none" if capture.bits is None else str(capture.bits),
        "clipped": "true" if capture.clipped else "false",
    }
    if capture.clipped:
        header["clip_level"] = "1.0"
    for i, target in enumerate(targets):
        dl.write_image(out / f"view{i}.exr", target, metadata={**header, "view": str(i)})
        dl.write_image(out / f"view{i}.png", target, bits=8)
    _write_text(out / "truth.json", dumps(truth) + "\n")
    return out


def write_preset(
    name: str,
    out_dir: str | os.PathLike,
    *,
    capture: Capture = Capture(),
    seed: int = 0,
    size: Sequence[int] | None = None,
) -> Path:
    """Write a preset's dataset folder (see `write_dataset` for its contents).

    **Arguments:**

    - `name`: a key of `PRESETS`.
    - `out_dir`: the folder to write.
    - `capture`: the capture model; `saturated` forces clipping (`preset_capture`). Keyword
        only argument.
    - `seed`: noise seed, integer `>= 0`. Keyword only argument.
    - `size`: `(width, height)` of every view, default 256x256. Keyword only argument.

    **Returns:**

    The folder's `Path`.
    """
    return write_dataset(
        preset_scene(name, size=size),
        out_dir,
        capture=preset_capture(name, capture=capture),
        seed=seed,
        preset=name,
        extra_files=preset_files(name, size=size),
    )


def write_random(
    n: int,
    out_dir: str | os.PathLike,
    *,
    seed: int,
    capture: Capture = Capture(),
    size: Sequence[int] | None = None,
    textures: bool = False,
) -> list[Path]:
    """Write `n` random problems into `out_dir/scene_000`, `out_dir/scene_001`, ...

    Scene `k` is `random_scene(seed=scene_seed(seed, k))` (with `textures`, passed through
    `add_textures`, its meshes and textures written beside it), and that scene seed also
    seeds its noise; both seeds and `k` are recorded in its `truth.json` under `"random"`.

    **Arguments:**

    - `n`: number of scenes, `>= 0`.
    - `out_dir`: the parent folder.
    - `seed`: integer `>= 0`. Keyword only argument.
    - `capture`: the capture model of every scene. Keyword only argument.
    - `size`: `(width, height)`, default 256x256. Keyword only argument.
    - `textures`: textured materials on UV spheres (`add_textures`). Keyword only argument.

    **Returns:**

    The folders, in order.
    """
    seed = _check_seed(seed, "write_random")
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"`write_random(n=...)` must be an integer >= 0, got {n!r}.")
    out = Path(out_dir)
    paths = []
    for k in range(n):
        s = scene_seed(seed, k)
        scene, files = random_scene(seed=s, size=size), {}
        if textures:
            scene, files = add_textures(scene, seed=s)
        paths.append(
            write_dataset(
                scene,
                out / f"scene_{k:03d}",
                capture=capture,
                seed=s,
                extra_files=files,
                info={"random": {"seed": seed, "index": k, "scene_seed": s,
                                 "textures": bool(textures)}},
            )
        )
    return paths


# The starting guess a fit of a dataset begins from when the truth is not to be used.
NEUTRAL = {"ambient": [0.1, 0.1, 0.1], "diffuse": [0.5, 0.5, 0.5],
           "specular": [0.5, 0.5, 0.5], "shininess": 10.0}


def neutral_scene(scene_file: str | os.PathLike) -> dl.Scene:
    """The scene of a dataset's `scene.json` with every material replaced by `NEUTRAL`; a
    textured field keeps its texture's size, wrap and filter, every texel at `NEUTRAL`'s
    colour for the field (ambient, diffuse or specular; 0 for emission)."""
    scene_file = Path(scene_file)
    data = json.loads(scene_file.read_text())
    data["materials"] = {
        name: {**NEUTRAL, **{f: v for f, v in fields.items() if isinstance(v, dict)}}
        for name, fields in data["materials"].items()
    }
    scene = dl.parse_scene(data, file=str(scene_file), folder=scene_file.parent)
    if not len(scene.textures):
        return scene
    neutral = lambda field: np.asarray(NEUTRAL.get(field, [0.0, 0.0, 0.0]), np.float64)
    textures = scene.textures.replace(
        t.filled(neutral(f)) for t, f in zip(scene.textures.textures, scene.textures.fields))
    materials = scene.materials
    with jax.enable_x64(True):  # the scene's materials are float64 (see `parse_scene`)
        for m, f in zip(textures.materials, textures.fields):
            materials = dataclasses.replace(materials, **{
                f: jnp.asarray(getattr(materials, f)).at[m].set(neutral(f))})
    return dataclasses.replace(scene, materials=materials, textures=textures)


def load_truth_textures(target_paths) -> dict[str, dict[str, np.ndarray]] | None:
    """The true textures of the scene beside the first of `target_paths` with a
    `truth.json` (a dataset written by `write_dataset`): per material and textured field,
    its linear texels `(H, W, 3)`; `None` without textures (or a truth)."""
    for path in target_paths:
        if path is None:
            continue
        scene_file = Path(path).parent / "scene.json"
        if (Path(path).parent / "truth.json").is_file() and scene_file.is_file():
            try:
                scene = dl.load_scene(scene_file)
            except dl.InputError:
                return None
            if not len(scene.textures):
                return None
            out: dict[str, dict[str, np.ndarray]] = {}
            for t, m, f in zip(scene.textures.textures, scene.textures.materials,
                               scene.textures.fields):
                out.setdefault(scene.material_names[m], {})[f] = np.asarray(t.texels)
            return out
    return None


def load_truth(target_paths) -> dict[str, dl.Material] | None:
    """The true materials from the `truth.json` that `write_dataset` puts beside the first of
    `target_paths` that has one; `None` when there is none (or it is not readable)."""
    for path in target_paths:
        if path is None:
            continue
        truth_file = Path(path).parent / "truth.json"
        if truth_file.is_file():
            try:
                block = json.loads(truth_file.read_text())["materials"]
                return dl.parse_materials(block, file=str(truth_file),
                                          folder=truth_file.parent)
            except (KeyError, ValueError, TypeError):
                return None
    return None
