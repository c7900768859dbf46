"""Human-facing output of a fit: errors against a known truth, the parameter table, the
comparison picture, the convergence plot (matplotlib, the optional `plot` extra)."""

from collections.abc import Mapping
from pathlib import Path

import numpy as np

import difflight as dl

from ._analysis import FitResult
from ._params import MATERIAL_FIELDS


def relative_errors(result: FitResult, truth: Mapping[str, dl.Material], *,
                    determined_only: bool = True) -> dict[str, float]:
    """Per free scalar, `|fit - truth| / max(|truth|, 1e-3)` (absolute for zero truths),
    keyed `material.field[c]` / `material.shininess`; with `determined_only` (default) only
    those with a standard error (undetermined ones have none)."""
    out = {}
    for name, fields in result.std_errors.items():
        for field in MATERIAL_FIELDS:
            if field not in fields:
                continue
            fitted = np.atleast_1d(np.asarray(getattr(result.materials[name], field), np.float64))
            true = np.atleast_1d(np.asarray(getattr(truth[name], field), np.float64))
            errors = np.atleast_1d(np.asarray(fields[field], np.float64))
            labels = ["shininess"] if field == "shininess" else [f"{field}[{c}]" for c in "rgb"]
            for label, f, t, e in zip(labels, fitted, true, errors):
                if determined_only and not np.isfinite(e):
                    continue
                out[f"{name}.{label}"] = float(abs(f - t) / max(abs(t), 1e-3))
    return out


def texture_errors(result: FitResult, truth_textures: Mapping[str, Mapping[str, np.ndarray]]
                   ) -> dict[str, dict[str, float]]:
    """Per fitted texture (`material.field`), the relative error `|fit - truth| / max(|truth|,
    1e-3)` over its observed texels: `max`, `median`, `p99`, and `observed` (the count)."""
    out = {}
    for name, fields in result.textures.items():
        for field, texture_fit in fields.items():
            seen = texture_fit.observed
            true = truth_textures.get(name, {}).get(field)
            if true is None or seen is None or not seen.any():
                continue
            fitted = np.asarray(texture_fit.texture.texels, np.float64)
            error = (np.abs(fitted - true) / np.maximum(np.abs(true), 1e-3))[seen]
            out[f"{name}.{field}"] = {"max": float(error.max()),
                                      "median": float(np.median(error)),
                                      "p99": float(np.quantile(error, 0.99)),
                                      "observed": int(seen.sum())}
    return out


def _fmt(x) -> str:
    return "   n/a   " if x is None or not np.isfinite(x) else f"{x:9.2e}"


def parameter_table(result: FitResult, truth: dict | None = None, *,
                    truth_textures: Mapping | None = None) -> str:
    """Fitted free parameters with standard errors (and truth), one line per scalar; one line
    per fitted texture (observed texels, median standard error, and with `truth_textures`
    the relative error over the observed texels)."""
    head = f"{'parameter':28s} {'fit':>9s}   {'std err':>9s}" + ("  truth" if truth else "")
    lines = [head, "-" * len(head)]
    for name, fields in result.std_errors.items():
        mat = result.materials[name]
        for field, errors in fields.items():
            values = np.atleast_1d(np.asarray(getattr(mat, field), np.float64))
            errors = np.atleast_1d(np.asarray(errors, np.float64))
            labels = [field] if field == "shininess" else [f"{field}[{c}]" for c in "rgb"]
            true = None
            if truth and name in truth:
                true = np.atleast_1d(np.asarray(getattr(truth[name], field), np.float64)).ravel()
            for k, (label, v, e) in enumerate(zip(labels, values, errors)):
                flag = "" if np.isfinite(e) else "  (undetermined)"
                t = f"  {true[k]:.6f}" if true is not None else ""
                lines.append(f"{name + '.' + label:28s} {v:9.6f} ± {_fmt(e)}{t}{flag}")
    errors = texture_errors(result, truth_textures) if truth_textures else {}
    for name, fields in result.textures.items():
        for field, texture_fit in fields.items():
            seen, se = texture_fit.observed, texture_fit.std_errors
            if seen is None:  # a field not free
                continue
            h, w = seen.shape
            # The median is over the texels with a standard error, which it counts: an
            # observed texel the targets do not determine has none.
            determined = texture_fit.determined
            line = (f"{name}.{field}: {w}x{h} texture, {int(seen.sum())} of {h * w} texels "
                    f"observed, {int(determined.sum())} determined, median std err "
                    f"{_fmt(float(np.median(se[determined])) if determined.any() else None)}")
            if f"{name}.{field}" in errors:
                e = errors[f"{name}.{field}"]
                line += (f"; relative error max {e['max']:.2e}, 99% {e['p99']:.2e}, median "
                         f"{e['median']:.2e}")
            lines.append(line)
    for u in result.undetermined:
        if u["combination"] is None:  # a set of parameters undetermined together
            lines.append(f"undetermined together: {', '.join(u['parameters'])}: "
                         f"{u['description']}")
        else:
            lines.append(f"undetermined: the images do not change along {u['description']}")
    return "\n".join(lines)


# Pixels left out of the fit (clipped, masked) in the pictures.
_LEFT_OUT = (1.0, 0.0, 1.0)
# The formats matplotlib writes for the pictures.
PLOT_EXTENSIONS = (".png", ".pdf", ".svg", ".jpg")


def _figure(path: Path):
    """A matplotlib `Figure` for `path`, or a one-line error naming it: matplotlib is the
    optional `plot` extra. A `Figure` draws on its own canvas: no pyplot, and the caller's
    backend stays."""
    if path.suffix.lower() not in PLOT_EXTENSIONS:
        raise dl.InputError(f"{path}: a picture is written as one of "
                            f"{', '.join(PLOT_EXTENSIONS)}, not '{path.suffix}'")
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise dl.InputError(f"{path}: the pictures need matplotlib "
                            "(pip install 'difflight[plot]')") from None
    return Figure


def _save(fig, path: Path) -> None:
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")  # atomic: renamed when written
    fig.savefig(tmp, dpi=100)
    tmp.replace(path)


def comparison_plot(target: np.ndarray, fitted: np.ndarray, path: str | Path, *,
                    pixel_use: np.ndarray | None = None, title: str = "") -> None:
    """Write target | fit | signed residual, labelled, to `path` (PNG, PDF, SVG or JPEG).

    `target` and `fitted` are linear `(H, W, 3)` images, shown sRGB-encoded and clipped to
    [0, 1]; the residual panel is `fit - target` averaged over R, G, B on a diverging scale
    symmetric about 0, with its colour bar. `pixel_use` (a `FitResult.pixel_use` entry: 0 no
    object, 1 in the fit, 2 left out) marks the pixels left out in magenta; without it every
    pixel counts.
    """
    path = Path(path)
    Figure = _figure(path)
    target, fitted = np.asarray(target, np.float64), np.asarray(fitted, np.float64)
    use = np.ones(target.shape[:2], np.uint8) if pixel_use is None else np.asarray(pixel_use)
    residual = np.where(use == 1, (fitted - target).mean(axis=-1), np.nan)
    scale = float(np.nanmax(np.abs(residual))) if np.any(use == 1) else 0.0
    scale = scale if scale > 0 else 1e-12
    shown = lambda image: np.array(dl.srgb_encode(np.clip(image, 0.0, 1.0)))
    marked = shown(target)
    marked[use == 2] = 0.5 * marked[use == 2] + 0.5 * np.array(_LEFT_OUT)
    height, width = target.shape[:2]
    fig = Figure(figsize=(11.5, 0.5 + 3.6 * height / max(width, 1)), layout="constrained")
    axes = fig.subplots(1, 3)
    axes[0].imshow(marked, interpolation="nearest")
    axes[0].set_title("target" + (" (magenta: left out)" if np.any(use == 2) else ""))
    axes[1].imshow(shown(fitted), interpolation="nearest")
    axes[1].set_title("fit")
    background = np.ones((height, width, 3)) * 0.85
    background[use == 2] = _LEFT_OUT
    axes[2].imshow(background, interpolation="nearest")
    image = axes[2].imshow(residual, cmap="RdBu_r", vmin=-scale, vmax=scale,
                           interpolation="nearest")
    axes[2].set_title(f"fit − target, mean of RGB (max |·| {scale:.2g})")
    fig.colorbar(image, ax=axes[2], shrink=0.9, label="linear radiance")
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    _save(fig, path)


def _truth_values(names, truth: Mapping[str, dl.Material]) -> np.ndarray:
    """The true value of each named free parameter (`material.field[c]`, `material.shininess`;
    NaN for a light colour or a material the truth does not hold)."""
    out = np.full(len(names), np.nan)
    for j, name in enumerate(names):
        material, _, rest = name.partition(".")
        if material not in truth:
            continue
        field, _, channel = rest.partition("[")
        value = np.asarray(getattr(truth[material], field, np.nan), np.float64)
        out[j] = value if not channel else value["rgb".index(channel[0])]
    return out


def convergence_plot(result: FitResult, path: str | Path, *,
                     truth: Mapping[str, dl.Material] | None = None) -> None:
    """Write the loss against step and against seconds (log loss axis) to `path`; with the
    `truth`, a third panel: the largest relative error of the determined parameters at each
    step (`relative_errors`'s measure). Needs `result.history` (`fit(..., history=True)`)."""
    path = Path(path)
    Figure = _figure(path)
    if not result.history:
        raise dl.InputError(f"{path}: the fit recorded no steps (fit(..., history=True))")
    steps = np.array([h[0] for h in result.history])
    seconds = np.array([h[1] for h in result.history])
    loss = np.maximum(np.array([h[2] for h in result.history]), 1e-300)
    errors = None
    if truth is not None and result.iterates and result.identifiability is not None:
        names = result.identifiability.names
        true = _truth_values(names, truth)
        determined = np.isfinite(result.identifiability.std_errors) & np.isfinite(true)
        if determined.any():
            iterates = np.stack(result.iterates)[:, determined]
            errors = np.max(np.abs(iterates - true[determined])
                            / np.maximum(np.abs(true[determined]), 1e-3), axis=1)
    fig = Figure(figsize=(13 if errors is not None else 9, 3.6), layout="constrained")
    axes = fig.subplots(1, 3 if errors is not None else 2)
    # Seconds on a linear axis, in ms for a short solve: a log axis over less than a decade
    # labels its minor ticks, which collide.
    unit, factor = ("ms", 1e3) if seconds.max(initial=0.0) < 2.0 else ("s", 1.0)
    for ax, x, label in ((axes[0], steps, "step"), (axes[1], seconds * factor, unit)):
        ax.semilogy(x, loss, marker="." if len(x) < 50 else None)
        ax.set_xlabel(label)
        ax.set_ylabel("loss ½Σr²")
    axes[0].set_title("loss by step")
    axes[1].set_title("loss by time")
    if errors is not None:
        axes[2].semilogy(steps, np.maximum(errors, 1e-17), marker="." if len(steps) < 50
                         else None, color="C2")
        axes[2].set_xlabel("step")
        axes[2].set_ylabel("max relative error")
        axes[2].set_title("parameter error against the truth")
    for ax in axes:
        ax.grid(True, which="major", alpha=0.4)
    fig.suptitle(f"{result.solver}: {result.iterations} steps")
    _save(fig, path)
