"""Read a fit's identifiability report: undetermined combinations, singular values, std errors.

`fitting.fit` looks at the Jacobian `J` of the residuals at the solution. From its singular
values `s_i` (colour columns in their own units, shininess in relative units) and the residual
noise level `sigma`, a direction `v_i` of parameter space is undetermined when `sigma / s_i`
exceeds 0.5; the others give the standard errors `sigma^2 (J^T J)^-1`. On noise-free targets
`sigma` is floored at 1e-6 of the target's RMS, so exact null directions still show.

The scene is the `default` preset with the per-light ambient of its point lights set to zero:
the only ambient light is then the global one, the same on every pixel, so in one image a
material's emission and ambient are confounded (only `emission + 0.15 * ambient` is seen). The
script fits it with emission free, once noise-free and once with Gaussian read noise
(`data_synth.Capture(noise_sigma=0.01)`), and prints for each the undetermined combinations, the
singular values, and the standard errors, which grow with the noise. It uses the `varpro`
method, which handles the exact null direction well (see the comment in `main`).

Run: `python examples/inspect_identifiability.py` (about 20 s on a laptop CPU at 64x64).
"""

import tempfile
from pathlib import Path

import numpy as np

import data_synth
import fitting
from data_synth import load_truth, neutral_scene


ALL_FIELDS = ("ambient", "diffuse", "specular", "emission", "shininess")


def confounded_scene(size: int) -> dict:
    """The `default` preset's scene file with no ambient from its (attenuated) point lights."""
    data = data_synth.preset_scene("default", size=(size, size))
    for light in data["lights"]:
        if light["type"] != "directional":
            light["ambient"] = [0.0, 0.0, 0.0]
    return data


def _report(label: str, result: fitting.FitResult) -> None:
    ident = result.identifiability
    print(f"\n== {label}: {result.solver}, {result.iterations} steps, "
          f"converged={result.converged} {result.reason}".rstrip())
    print(f"noise level sigma = {ident.sigma:.3g}; RMSE {result.rmse:.3g}")
    print(f"result.undetermined ({len(result.undetermined)}):")
    for u in result.undetermined:
        print(f"  the images do not change along {u['description']}")
    s = ident.singular_values
    bad = ident.sigma / np.maximum(s, 1e-300) > 0.5
    shown = np.array2string(s, precision=2, max_line_width=96, separator=" ")
    print(f"singular values ({len(s)}, {int(bad.sum())} with sigma / s > 0.5):\n{shown}")


def main(*, size=64, out=None, noise_sigma=0.01, seed=0, method="varpro") -> dict:
    out = Path(tempfile.mkdtemp(prefix="inspect_identifiability-") if out is None else out)
    data = confounded_scene(size)
    results = {}
    for label, capture in (("noise-free", data_synth.Capture()),
                           (f"noise {noise_sigma}", data_synth.Capture(noise_sigma=noise_sigma))):
        folder = data_synth.write_dataset(data, out / label.replace(" ", "_"), capture=capture,
                                          seed=seed)
        scene = neutral_scene(folder / "scene.json")
        sigma = capture.noise_sigma or None
        # Variable projection solves the colours in closed form. Plain LM (method="joint") crawls
        # here: the truth's emission is 0, on the |y| kink of its parametrisation, along a null
        # direction, and stops at max_steps=256 (the loss falling ~5% a step), not converged.
        results[label] = fitting.fit(scene, free=ALL_FIELDS, method=method, noise_sigma=sigma)
        _report(label, results[label])
    truth = load_truth([folder / "view0.exr"])

    clean, noisy = results.values()
    names = clean.identifiability.names
    se_clean = clean.identifiability.std_errors
    se_noisy = noisy.identifiability.std_errors
    print("\n== standard errors (n/a: undetermined); truth and the noisy fit beside them")
    print(f"{'parameter':20s} {'noise-free':>10s} {'noisy':>10s}  {'truth':>8s} {'noisy fit':>9s}")
    z = np.full(len(names), np.nan)
    for i, name in enumerate(names):
        t, f = _value(truth, name), _value(noisy.materials, name)
        z[i] = abs(f - t) / se_noisy[i]
        print(f"{name:20s} {_fmt(se_clean[i])} {_fmt(se_noisy[i])}  {t:8.4f} {f:9.4f}")
    both = np.isfinite(se_clean) & np.isfinite(se_noisy)
    ratio = se_noisy[both] / se_clean[both]
    sigmas = noisy.identifiability.sigma / clean.identifiability.sigma
    print(f"noise {noise_sigma} multiplies the {int(both.sum())} finite standard errors by "
          f"{ratio.min():.3g} to {ratio.max():.3g}: sigma grew {sigmas:.3g}-fold and the "
          "Jacobian barely changed, so the errors scale with sigma")
    print(f"noisy fit: the determined parameters lie within {np.nanmax(z):.2f} standard errors "
          "of the truth; the undetermined ones can be anywhere along their combination")
    return {
        "clean": clean,
        "noisy": noisy,
        "names": names,
        "std_error_ratio": dict(zip(np.asarray(names)[both].tolist(), ratio.tolist())),
        "max_z": float(np.nanmax(z)),
        "truth": truth,
    }


def _value(materials, name: str) -> float:
    """The value of a parameter named like `clay.ambient[g]` or `clay.shininess`."""
    material, rest = name.split(".", 1)
    attr, _, channel = rest.partition("[")
    value = np.asarray(getattr(materials[material], attr), np.float64)
    return float(value if not channel else value["rgb".index(channel[0])])


def _fmt(x: float) -> str:
    return f"{'n/a':>10s}" if not np.isfinite(x) else f"{x:10.2e}"


if __name__ == "__main__":
    main()
