"""Human-facing output of a fit: the parameter table, the comparison picture, the plot."""

import json
from pathlib import Path

import numpy as np

import difflight as dl

from ._fit import FitResult


def load_truth(target_paths) -> dict[str, dl.Material] | None:
    """True materials from a data_synth `truth.json` beside the first target, if there is one."""
    for path in target_paths:
        if path is None:
            continue
        truth_file = Path(path).parent / "truth.json"
        if truth_file.is_file():
            try:
                block = json.loads(truth_file.read_text())["materials"]
                return dl.parse_materials(block, file=str(truth_file))
            except (KeyError, ValueError, TypeError):
                return None
    return None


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
    """Loss against iteration and against time, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([h[0] for h in result.history])
    seconds = np.array([h[1] for h in result.history])
    loss = np.maximum(np.array([h[2] for h in result.history]), 1e-300)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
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
    plt.close(fig)
    tmp.replace(path)
