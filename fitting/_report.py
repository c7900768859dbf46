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


def _fmt(x) -> str:
    return "   n/a   " if x is None or not np.isfinite(x) else f"{x:9.2e}"


def parameter_table(result: FitResult, truth: dict | None = None) -> str:
    """Fitted free parameters with standard errors (and truth), one line per scalar."""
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
    for u in result.undetermined:
        if u["combination"] is None:  # a set of parameters undetermined together
            lines.append(f"undetermined together: {', '.join(u['parameters'])}: "
                         f"{u['description']}")
        else:
            lines.append(f"undetermined: the images do not change along {u['description']}")
    return "\n".join(lines)


def comparison_image(target: np.ndarray, fitted: np.ndarray) -> np.ndarray:
    """target | fit | residual side by side, linear RGB (residual magnified 4x around gray)."""
    residual = np.clip(0.5 + 4.0 * (fitted - target), 0.0, 1.0)
    # The residual panel is built in display space: undo the sRGB encoding the writer applies.
    residual = np.asarray(dl.srgb_decode(residual))
    gap = np.ones((target.shape[0], 4, 3))
    return np.concatenate([target, gap, fitted, gap, residual], axis=1)


def convergence_plot(result: FitResult, path: Path) -> None:
    """Loss against iteration and against time, log scale (needs `result.history`)."""
    try:
        # A `Figure` draws on its own canvas: no pyplot, and the caller's backend stays.
        from matplotlib.figure import Figure
    except ImportError:
        raise dl.InputError(f"{path}: the convergence plot needs matplotlib "
                            "(pip install 'difflight[plot]')") from None
    steps = np.array([h[0] for h in result.history])
    seconds = np.array([h[1] for h in result.history])
    loss = np.maximum(np.array([h[2] for h in result.history]), 1e-300)
    fig = Figure(figsize=(9, 3.5))
    axes = fig.subplots(1, 2)
    axes[0].semilogy(steps, loss)
    axes[0].set_xlabel("step")
    axes[1].loglog(np.maximum(seconds, 1e-6), loss)
    axes[1].set_xlabel("seconds")
    for ax in axes:
        ax.set_ylabel("loss 0.5·Σr²")
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"{result.solver}: {result.iterations} steps")
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=100)
    tmp.replace(path)
