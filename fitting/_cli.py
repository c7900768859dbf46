"""The `difflight` command line: render, synth, fit, bench and demo.

Bad input exits with status 2 and one line on stderr naming the file and field; a fit that does
not converge exits with status 1 and its reason.
"""

import argparse
import dataclasses
import json
import os
import runpy
import sys
import warnings
from pathlib import Path

import numpy as np

import difflight as dl

from ._cache import use_compilation_cache
from ._fit import fit, read_targets
from ._report import (
    PLOT_EXTENSIONS,
    comparison_plot,
    convergence_plot,
    parameter_table,
    relative_errors,
)
from ._solvers import make_solver


def _output_paths(out: Path, count: int) -> list[Path]:
    if count == 1:
        return [out]
    return [out.with_name(f"{out.stem}_{i}{out.suffix}") for i in range(count)]


def _check_output(path: Path, extensions=dl.SUPPORTED_EXTENSIONS) -> None:
    if path.suffix.lower() not in extensions:
        raise dl.InputError(
            f"{path}: unsupported output format '{path.suffix}' "
            f"(use one of {', '.join(extensions)})"
        )
    if not path.parent.is_dir():
        raise dl.InputError(f"{path}: output folder {path.parent} does not exist")


def _target_paths(scene: dl.Scene, folder: Path | None) -> list[Path]:
    """Where `render` writes without an output file: each view's `target`, or that file's
    name in `folder`, so that `render` then `fit` needs no renaming."""
    paths = []
    for i, view in enumerate(scene.views):
        if view.target is None:
            where = f"views[{i}]" if len(scene.views) > 1 else "the scene"
            raise dl.InputError(f"{scene.path}: {where} names no 'target' to render to "
                                "(give -o OUT.exr, or a 'target' to every view)")
        path = view.target if folder is None else folder / view.target.name
        if path in paths:
            raise dl.InputError(f"{scene.path}: views[{paths.index(path)}] and views[{i}] "
                                f"would both be written to {path}")
        if path.suffix.lower() not in dl.SUPPORTED_EXTENSIONS:
            raise dl.InputError(f"{scene.path}: views[{i}].target: cannot render to "
                                f"'{path.suffix}' (use one of "
                                f"{', '.join(dl.SUPPORTED_EXTENSIONS)})")
        paths.append(path)
    return paths


def _render(args) -> int:
    out = None if args.output is None else Path(args.output)
    if out is not None and not out.is_dir():
        _check_output(out)
    scene = dl.load_scene(args.scene)
    if out is None or out.is_dir():
        paths = _target_paths(scene, out)
    else:
        paths = _output_paths(out, len(scene.views))
    images = scene.render()
    for path, image in zip(paths, images):
        path.parent.mkdir(parents=True, exist_ok=True)
        dl.write_image(path, image)
        print(f"wrote {path}")
    return 0


def _progress():
    """A `fit(..., history=...)` callback that prints the loss of long fits, twice a second
    after the first."""
    last = 0.0

    def on_step(step: int, seconds: float, loss: float) -> None:
        nonlocal last
        if seconds > 1.0 and seconds - last > 0.5:
            last = seconds
            print(f"  step {step + 1:5d}  loss {loss:.6e}  {seconds:6.1f} s", flush=True)

    return on_step


def _free_option(values: list[str]):
    """`--free`: `FIELDS` for every material, or one `NAME:FIELDS` per material (repeated);
    FIELDS comma-separated."""
    split = lambda text: [f.strip() for f in text.split(",") if f.strip()]
    named = [v for v in values if ":" in v]
    if not named:
        return [f for v in values for f in split(v)]
    if len(named) != len(values):
        raise dl.InputError("--free: give FIELDS for every material, or NAME:FIELDS per "
                            "material, not both")
    return {name.strip(): split(fields) for name, _, fields in
            (v.partition(":") for v in values)}


def _init_option(value: str, scene: dl.Scene) -> tuple[dl.Scene, dl.Material]:
    """`--init`: `neutral` (every material at data_synth's neutral guess, every texture
    flat at it), or a JSON file with a `materials` block (a result or a scene file) for the
    materials it names: a textured field of the scene starts from the file's texture (of
    the scene's size), or flat at the file's colour. **Returns:** the scene with those
    start textures, and the start materials."""
    from data_synth import NEUTRAL

    if value == "neutral":
        table = {name: dict(NEUTRAL) for name in scene.material_names}
        given, textures = dl.parse_material_textures(table, file=value)
    else:
        try:
            table = json.loads(Path(value).read_text())["materials"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise dl.InputError(f"--init {value}: not 'neutral' nor a JSON file with a "
                                f"'materials' block ({type(e).__name__})") from None
        given, textures = dl.parse_material_textures(table, file=value,
                                                     folder=Path(value).parent)
    names = scene.material_names
    for name, fields in textures.items():
        for field, texture in fields.items():
            own = scene.textures.get(names.index(name), field) if name in names else None
            if name in names and own is None:
                raise dl.InputError(f"--init {value}: materials.{name}.{field} is a texture, "
                                    f"but the scene's {name}.{field} is one colour")
            if own is not None and own.shape != texture.shape:
                raise dl.InputError(
                    f"--init {value}: materials.{name}.{field} is a "
                    f"{texture.shape[0]}x{texture.shape[1]} texture, the scene's "
                    f"{own.shape[0]}x{own.shape[1]}")
    start = []
    for texture, m, field in zip(scene.textures.textures, scene.textures.materials,
                                 scene.textures.fields):
        name = names[m]
        if field in textures.get(name, {}):
            start.append(texture.with_texels(textures[name][field].texels))
        elif name in given:
            start.append(texture.filled(getattr(given[name], field)))
        else:
            start.append(texture)
    scene = dataclasses.replace(scene, textures=scene.textures.replace(start))
    current = dict(zip(names, dl.unstack_materials(scene.materials)))
    return scene, dl.stack_materials([given.get(name, current[name]) for name in names])


def _mask_option(paths: list[str], scene: dl.Scene) -> list:
    """`--mask`: one image per view; the pixels where it is 0 are left out."""
    if len(paths) != len(scene.views):
        raise dl.InputError(f"--mask: {len(paths)} mask(s) given but the scene has "
                            f"{len(scene.views)} view(s)")
    return [(dl.read_image(p, size=(v.camera.width, v.camera.height), encoding="linear")
             .pixels.max(axis=-1) > 0).astype(np.float64) for p, v in zip(paths, scene.views)]


def _fitted_textures(scene: dl.Scene, result) -> dl.MaterialTextures:
    """The scene's texture slots over the result's fitted textures."""
    names = scene.material_names
    return scene.textures.replace(result.textures[names[m]][f] for m, f in zip(
        scene.textures.materials, scene.textures.fields))


def _fit(args) -> int:
    from data_synth import load_truth, load_truth_textures

    out = Path(args.output)
    if not out.parent.is_dir():
        raise dl.InputError(f"{out}: output folder {out.parent} does not exist")
    for extra in (args.plot, args.convergence):
        if extra is not None:
            _check_output(Path(extra), PLOT_EXTENSIONS)
    if args.mtl is not None:
        _check_output(Path(args.mtl), (".mtl",))
    scene = dl.load_scene(args.scene)
    if args.target:
        if len(args.target) != len(scene.views):
            raise dl.InputError(
                f"--target: {len(args.target)} target(s) given but {args.scene} has "
                f"{len(scene.views)} view(s)"
            )
        paths = [Path(t) for t in args.target]
    else:
        paths = [view.target for view in scene.views]
        for i, path in enumerate(paths):
            if path is None:
                raise dl.InputError(
                    f"{args.scene}: views[{i}] has no 'target' and no --target was given"
                )
    targets = read_targets(scene, paths)  # read once: the --plot picture shows them too
    kwargs = {}
    if args.free:
        kwargs["free"] = _free_option(args.free)
    if args.free_lights:
        kwargs["free_lights"] = [f.strip() for f in args.free_lights.split(",") if f.strip()]
    if args.init:
        scene, kwargs["init"] = _init_option(args.init, scene)
    if args.mask:
        kwargs["weights"] = _mask_option(args.mask, scene)
    # `--solver varpro` (older spelling) is `--method varpro` with its default solver, lm.
    if args.solver == "varpro" and args.method == "joint":
        raise dl.InputError("--solver varpro is --method varpro: it cannot go with --method "
                            "joint")
    method = "varpro" if args.solver == "varpro" else args.method
    name = "lm" if args.solver in (None, "varpro") else args.solver
    solver = name
    if args.rtol is not None or args.atol is not None:
        solver = make_solver(name, dtype=args.dtype, rtol=args.rtol, atol=args.atol,
                             max_steps=args.max_steps if name == "adam" else None)
    # A per-step record is a host callback in the solve, which keeps the solve out of the
    # compilation cache: only when a plot or progress is asked for (NonlinearCG has none).
    if name == "ncg" and args.convergence:
        raise dl.InputError("--convergence: the ncg solver reports no steps to plot")
    history = False
    if name != "ncg" and (args.convergence or args.verbose):
        history = _progress() if args.verbose else True
    result = fit(
        scene, targets, solver=solver, method=method, max_steps=args.max_steps,
        dtype=args.dtype, noise_sigma=args.noise_sigma, history=history,
        clip_level=args.clip_level, texture_smoothness=args.texture_smoothness, **kwargs,
    )
    since_start = _process_seconds()
    if since_start is not None:
        result = dataclasses.replace(result, timings={
            "import": args.import_seconds, **result.timings, "total": since_start})
    truth = load_truth(paths)
    print(parameter_table(result, truth, truth_textures=load_truth_textures(paths)
                          if result.textures else None))
    print(
        f"{result.solver}: {result.iterations} steps, loss {result.loss:.3e}, "
        f"RMSE {result.rmse:.3e}, {result.seconds * 1e3:.1f} ms "
        f"(+{result.compile_seconds:.2f} s compile)"
    )
    for counts in result.pixels:
        print(f"views[{counts['view']}]: {counts['used_values']} of {counts['values']} covered "
              f"values used ({counts['clipped_values']} clipped, {counts['masked_values']} "
              f"masked); {counts['covered']} of {counts['frame']} pixels covered, "
              f"{counts['back_facing']} of them back-facing")
    for note in result.notes:
        print(f"note: {note}")
    if result.saturated_pixels:
        print(f"{result.saturated_pixels} pixels have a vertex colour clamped at 1 or 0 "
              "(clamp_vertex_color): those vertices pass no gradient")
    # The stages add up to the whole process (`total`), so a user sees where time went.
    print("seconds: " + ", ".join(f"{k} {v:.3f}" for k, v in result.timings.items()))
    result.save(out)
    print(f"wrote {out}" + (" and its textures beside it" if result.textures else ""))
    if args.mtl is not None:
        mtl = Path(args.mtl)
        written = dl.write_mtl(mtl, result.materials, textures={
            name: {field: t.texture for field, t in fields.items()}
            for name, fields in result.textures.items()})
        obj = dl.write_obj(mtl.with_suffix(".obj"), scene, mtllib=mtl.name)
        print(f"wrote {mtl} and {obj}" + (f" ({len(written) - 1} textures beside them)"
                                          if len(written) > 1 else ""))
    if args.plot:
        fitted = scene.render(dl.stack_materials(result.materials.values()),
                              _fitted_textures(scene, result))
        for i, (path, target, image, use) in enumerate(zip(
            _output_paths(Path(args.plot), len(fitted)), targets, fitted, result.pixel_use
        )):
            comparison_plot(target.pixels, image, path, pixel_use=use,
                            title=f"views[{i}]: {paths[i].name}")
            print(f"wrote {path}")
    if args.convergence:
        convergence_plot(result, Path(args.convergence), truth=truth)
        print(f"wrote {args.convergence}")
    if not result.converged:
        print(f"difflight: fit did not converge: {result.reason}", file=sys.stderr)
        return 1
    return 0


def _synth(args) -> int:
    import data_synth

    if args.list:
        for name, description in data_synth.PRESETS.items():
            print(f"{name:12s} {description}")
        return 0
    if args.out is None or (args.preset is None) == (args.random is None):
        raise dl.InputError(
            "synth: give --list, or --out DIR with one of --preset NAME, --random N"
        )
    if args.textures and args.random is None:
        raise dl.InputError("--textures: applies to --random scenes (a preset has its own "
                            "materials)")
    if args.preset is not None and args.preset not in data_synth.PRESETS:
        raise dl.InputError(
            f"--preset: unknown preset '{args.preset}' "
            f"(choose from {', '.join(data_synth.PRESETS)})"
        )
    try:
        capture = data_synth.Capture(
            noise_sigma=args.noise_sigma, photons=args.photons, bits=args.bits
        )
    except ValueError as e:
        raise dl.InputError(f"synth: {e}") from None
    size = tuple(args.size) if args.size else None
    if args.preset is not None:
        folders = [data_synth.write_preset(
            args.preset, args.out, capture=capture, seed=args.seed, size=size
        )]
    else:
        folders = data_synth.write_random(
            args.random, args.out, seed=args.seed, capture=capture, size=size,
            textures=args.textures,
        )
    for folder in folders:
        print(f"wrote {folder}")
    return 0


def _bench(args) -> int:
    script = Path(__file__).resolve().parent.parent / "benchmarks" / "bench.py"
    if not script.is_file():
        raise dl.InputError(f"bench: {script} not found (the benchmark runs from a source "
                            "checkout of difflight)")
    argv = ["--out", args.out, "--runs", str(args.runs)] + (["--quick"] if args.quick else [])
    sys.argv = [str(script), *argv]
    runpy.run_path(str(script), run_name="__main__")
    return 0


def _demo(args) -> int:
    """The whole job on the built-in default scene: synthesize the `default` preset, fit its
    materials from a neutral guess, print truth against fit, and write the pictures."""
    from data_synth import load_truth, neutral_scene, write_preset

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    folder = write_preset("default", out / "data", seed=0, size=args.size)
    print(f"synthesized the default preset into {folder}")
    scene = neutral_scene(folder / "scene.json")
    targets = [dl.read_image(view.target) for view in scene.views]
    result = fit(scene, targets, history=_progress())
    truth = load_truth([view.target for view in scene.views])
    print(parameter_table(result, truth))
    errors = relative_errors(result, truth)
    worst = max(errors, key=errors.get)
    print(
        f"{result.solver}: {result.iterations} steps in {result.seconds * 1e3:.1f} ms "
        f"(+{result.compile_seconds:.2f} s compile); worst relative error "
        f"{errors[worst]:.2e} ({worst})"
    )
    result.save(out / "result.json")
    fitted = scene.render(dl.stack_materials(result.materials.values()))
    dl.write_image(out / "fit.exr", fitted[0])
    written = [out / "result.json", out / "fit.exr"]
    try:
        comparison_plot(targets[0].pixels, fitted[0], out / "fit.png",
                        pixel_use=result.pixel_use[0], title="views[0] of the default preset")
        convergence_plot(result, out / "convergence.png", truth=truth)
        written += [out / "fit.png", out / "convergence.png"]
    except dl.InputError as e:  # matplotlib is optional
        print(f"skipped the pictures: {e}")
    print(f"wrote {', '.join(map(str, written))} (fit.png: target | fit | signed residual)")
    if not result.converged:
        print(f"difflight: fit did not converge: {result.reason}")
        return 1
    return 0


def _add_max_memory(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-memory", metavar="SIZE",
                   help="memory limit for the input's frames, meshes, images and fits, checked "
                   "before they are allocated, e.g. 8G or 500M (default: $DIFFLIGHT_MAX_MEMORY, "
                   "else 75%% of the memory available)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="difflight", description="Differentiable GL Phong lighting: render and fit materials."
    )
    parser.add_argument("--version", action="version", version=f"difflight {dl.__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("render", help="render a scene file's views to images")
    p.add_argument("scene", help="scene JSON file")
    p.add_argument("-o", "--output",
                   help="output image (.exr .hdr .tif .png; OUT_0, OUT_1... per view), or a "
                   "folder to write each view's target file name in (default: each view's "
                   "'target', folders made as needed)")
    _add_max_memory(p)
    p.set_defaults(run=_render)

    p = sub.add_parser("fit", help="fit materials of a scene to target images")
    p.add_argument("scene", help="scene JSON file (its materials are the starting guess)")
    p.add_argument("--target", nargs="+", help="target images, paired with the views in order")
    p.add_argument("-o", "--output", required=True, help="result JSON file")
    p.add_argument("--solver", default=None, metavar="NAME",
                   help="the optimistix solver: lm (Levenberg-Marquardt, default), "
                   "gauss_newton, dogleg, bfgs, lbfgs, ncg, adam (varpro: --method varpro)")
    p.add_argument("--method", default="auto", choices=("auto", "joint", "varpro"),
                   help="joint: the solver moves every free parameter; varpro: variable "
                   "projection, colours in closed form and the solver over shininess; auto "
                   "(default): varpro where it applies (lm, light colours fixed, float64, "
                   "no vertex clamping), else joint")
    p.add_argument("--free", action="append", metavar="[NAME:]FIELDS",
                   help="comma-separated material fields to fit, for every material, or "
                   "NAME:FIELDS per material (repeat the option; the others stay fixed; "
                   "default: ambient,diffuse,specular,shininess)")
    p.add_argument("--free-lights", metavar="FIELDS",
                   help="comma-separated light colour fields to fit too (ambient, diffuse, "
                   "specular; default: none)")
    p.add_argument("--init", metavar="neutral|FILE",
                   help="the starting materials: 'neutral' (data_synth's neutral guess) or a "
                   "JSON file with a 'materials' block, e.g. a result (default: the scene's)")
    p.add_argument("--mask", nargs="+", metavar="IMAGE",
                   help="one image per view: its zero pixels are left out (a target's alpha "
                   "channel already masks; default: none)")
    p.add_argument("--plot", metavar="PICTURE",
                   help="write target | fit | signed residual per view, left-out pixels "
                   "marked (.png .pdf .svg .jpg; NAME_i per view when several; needs the "
                   "plot extra)")
    p.add_argument("--convergence", metavar="PICTURE",
                   help="write the loss by step and by time, and with a truth.json beside "
                   "the targets the parameter error by step (.png .pdf .svg .jpg)")
    p.add_argument("--dtype", default="float64", choices=("float64", "float32"),
                   help="precision of the fit (default: float64; the analysis is float64)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="the solver's step limit (default: 256 for lm, gauss_newton, dogleg "
                   "and varpro; 2000 bfgs, lbfgs; 20000 ncg; 3000 adam)")
    p.add_argument("--rtol", type=float, default=None,
                   help="the solver's relative tolerance (default: 1e-10 in float64, 1e-6 "
                   "in float32)")
    p.add_argument("--atol", type=float, default=None,
                   help="the solver's absolute tolerance, > 0 (default: as --rtol)")
    p.add_argument("--clip-level", type=float, default=None,
                   help="leave out target values at or above it (clipped highlights); default: "
                   "1 for 8/16-bit files, and for float files with many values at exactly 1; "
                   "inf keeps every value")
    p.add_argument("--noise-sigma", type=float, default=None,
                   help="known noise level: a fit far above it counts as not converged")
    p.add_argument("--mtl", metavar="OUT.mtl",
                   help="also write the fitted materials as an MTL file (textures as 16-bit PNG "
                        "beside it) and the scene's objects as OUT.obj using them")
    p.add_argument("--texture-smoothness", type=float, default=0.0, metavar="LAMBDA",
                   help="textured scenes: weight of a Laplacian prior over neighbouring texels "
                   "(fills unseen texels, shrinks the standard errors; default 0: none)")
    p.add_argument("--verbose", action="store_true",
                   help="print the loss of long fits as they run (the solve is then not "
                   "cached); the seconds of each stage are printed (and in the result's "
                   "'timings') either way")
    _add_max_memory(p)
    p.set_defaults(run=_fit)

    p = sub.add_parser("synth", help="write synthetic targets with known ground truth")
    p.add_argument("--list", action="store_true", help="list the presets")
    p.add_argument("--preset", help="preset name (see --list)")
    p.add_argument("--random", type=int, metavar="N", help="write N random scenes")
    p.add_argument("--textures", action="store_true",
                   help="--random: textured materials on UV spheres (each object with "
                        "probability 1/2, the first always)")
    p.add_argument("--out", help="output folder")
    p.add_argument("--noise-sigma", type=float, default=0.0, help="Gaussian read noise sigma")
    p.add_argument("--photons", type=float, default=None, help="photon count at white (shot noise)")
    p.add_argument("--bits", type=int, choices=(8, 16), default=None, help="sRGB quantization")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"))
    _add_max_memory(p)
    p.set_defaults(run=_synth)

    p = sub.add_parser("bench", help="run time against error for every solver (BENCHMARKS.md)")
    p.add_argument("--quick", action="store_true", help="a reduced set, under a minute")
    p.add_argument("--out", default="bench_out", help="output folder (default: bench_out)")
    p.add_argument("--runs", type=int, default=5, help="timed runs per solver (median)")
    p.set_defaults(run=_bench)

    p = sub.add_parser("demo", help="the main job on the built-in default scene")
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"),
                   help="image size (default: the preset's)")
    _add_max_memory(p)
    p.set_defaults(run=_demo)
    return parser


def _process_seconds() -> float | None:
    """Seconds since this process started (from Linux's /proc, to 10 ms), or `None`."""
    try:
        with open("/proc/self/stat") as stat, open("/proc/uptime") as uptime:
            # Field 22, the start time in clock ticks after boot; the name before it may hold
            # spaces, so count from the ")" that closes it.
            started = int(stat.read().rsplit(")", 1)[1].split()[19])
            return float(uptime.read().split()[0]) - started / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def main(argv: list[str] | None = None) -> int:
    import_seconds = _process_seconds()
    use_compilation_cache()
    args = _parser().parse_args(argv)
    args.import_seconds = import_seconds
    with warnings.catch_warnings():
        warnings.showwarning = _print_note
        return _run(args)


def _print_note(message, category, filename, lineno, file=None, line=None) -> None:
    """`warnings.showwarning` for the command line: a difflight note as one line."""
    if issubclass(category, dl.InputNote):
        print(f"difflight: note: {message}", file=sys.stderr)
    else:
        print(warnings.formatwarning(message, category, filename, lineno, line), end="",
              file=sys.stderr)


def _run(args) -> int:
    try:
        if getattr(args, "max_memory", None) is not None:
            # Every check of this process (scene, meshes, images, fits) reads it there.
            limit = dl.limits.parse_size(args.max_memory, what="--max-memory")
            os.environ[dl.limits.MAX_MEMORY_ENV] = str(limit)
        return args.run(args)
    except dl.InputError as e:
        print(f"difflight: error: {e}", file=sys.stderr)
        return 2
    except (MemoryError, RecursionError) as e:  # past the checks: still one line, exit 2
        print(f"difflight: error: the input is too large for this machine "
              f"({type(e).__name__}; see --max-memory)", file=sys.stderr)
        return 2


def console() -> None:
    """The `difflight` console script: `main`, then exit at once, without Python's teardown
    of jax's runtime and threads (~0.4 s that a user of the command line would wait for:
    everything is written and flushed by then)."""
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    console()
