"""A fingerprint of fits: every number a set of fits reports, as JSON, to compare a refactor's
fits with those before it (`--against OLD.json` prints the largest relative difference per
case and fails above `--tolerance`).

Run: `python benchmarks/fingerprint.py --out new.json [--against old.json]`.

The cases: the default preset with every solver and method, float32, free light colours,
`fit_many`, the textured preset, and random textured scenes; small frames so that the whole
set runs in a few minutes.
"""

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

import data_synth
import fitting


SIZE = (96, 96)


def _numbers(result: fitting.FitResult) -> dict:
    """Every reported number of `result`, flattened to `{name: float}`."""
    out = {"loss": result.loss, "rmse": result.rmse, "converged": float(result.converged)}
    for name, material in result.materials.items():
        for field in ("emission", "ambient", "diffuse", "specular", "shininess"):
            for k, v in enumerate(np.ravel(np.asarray(getattr(material, field)))):
                out[f"{name}.{field}[{k}]"] = float(v)
    for name, fields in result.std_errors.items():
        for field, values in fields.items():
            for k, v in enumerate(np.ravel(np.asarray(values, float))):
                out[f"se:{name}.{field}[{k}]"] = float(v)
    for key, rgb in result.light_colors.items():
        for k, v in enumerate(rgb):
            out[f"light:{key}[{k}]"] = float(v)
    for name, fields in result.textures.items():
        for field, fitted in fields.items():
            texels = np.asarray(fitted.texture.texels, np.float64)
            out[f"tex:{name}.{field}.sum"] = float(texels.sum())
            out[f"tex:{name}.{field}.sumsq"] = float((texels ** 2).sum())
            if fitted.std_errors is not None:
                se = np.asarray(fitted.std_errors)
                out[f"texse:{name}.{field}.sum"] = float(se[np.isfinite(se)].sum())
    out["undetermined"] = float(len(result.undetermined))
    return out


def _cases(folder: Path):
    default = data_synth.write_preset("default", folder / "default", size=SIZE)
    scene = data_synth.neutral_scene(default / "scene.json")
    for solver in ("lm", "gauss_newton", "dogleg", "bfgs"):
        yield f"default/{solver}", lambda s=solver: fitting.fit(scene, solver=s)
    yield "default/joint", lambda: fitting.fit(scene, method="joint")
    yield "default/float32", lambda: fitting.fit(scene, dtype="float32")
    yield "default/free_lights", lambda: fitting.fit(
        scene, free_lights=("diffuse",), method="joint")
    randoms = data_synth.write_random(3, folder / "random", seed=3, size=(64, 64))
    scenes = [data_synth.neutral_scene(p / "scene.json") for p in randoms]
    yield "fit_many", lambda: fitting.fit_many(scenes)[0]
    textured = data_synth.write_preset("textured", folder / "textured", size=(64, 64))
    tscene = data_synth.neutral_scene(textured / "scene.json")
    yield "textured/lm", lambda: fitting.fit(tscene)
    yield "textured/bfgs", lambda: fitting.fit(tscene, solver="bfgs")
    trandoms = data_synth.write_random(2, folder / "random_tex", seed=5, size=(96, 96),
                                       textures=True)
    tscenes = [data_synth.neutral_scene(p / "scene.json") for p in trandoms]
    yield "random_textures", lambda: [fitting.fit(s) for s in tscenes]


def fingerprint() -> dict:
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, run in _cases(Path(tmp)):
            results = run()
            results = results if isinstance(results, list) else [results]
            out[name] = [_numbers(r) for r in results]
            print(f"{name}: {[r.solver for r in results]}", file=sys.stderr)
    return out


def _largest_difference(old: list[dict], new: list[dict]) -> tuple[float, str]:
    worst, where = 0.0, ""
    for a, b in zip(old, new):
        for key in sorted(set(a) | set(b)):
            x, y = a.get(key, math.nan), b.get(key, math.nan)
            if x == y or (math.isnan(x) and math.isnan(y)):
                continue
            d = abs(x - y) / max(abs(x), abs(y), 1e-12)
            if not d <= worst:
                worst, where = d, key
    return worst, where


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--against", type=Path)
    parser.add_argument("--tolerance", type=float, default=1e-10)
    args = parser.parse_args(argv)
    new = fingerprint()
    args.out.write_text(json.dumps(new, indent=1))
    if args.against is None:
        return 0
    old = json.loads(args.against.read_text())
    failed = False
    for case in sorted(set(old) | set(new)):
        if case not in old or case not in new:
            print(f"{case}: only in {'new' if case in new else 'old'}")
            failed = True
            continue
        worst, where = _largest_difference(old[case], new[case])
        print(f"{case}: largest relative difference {worst:.3g} ({where})")
        failed |= not worst <= args.tolerance
    return int(failed)


if __name__ == "__main__":
    sys.exit(main())
