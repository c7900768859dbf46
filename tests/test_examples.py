"""The scripts in `examples/` run, at a small size, and show what their docstrings claim."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

import difflight as dl
import fitting


EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _load(name: str):
    """Import `examples/<name>.py` by path (the folder is not a package)."""
    spec = importlib.util.spec_from_file_location(f"examples_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _involved(result) -> set[str]:
    return {p for u in result.undetermined for p in u["parameters"]}


def test_fit_preset(tmp_path, capsys):
    result = _load("fit_preset").main(size=32, out=tmp_path)
    assert result.converged, result.reason
    assert result.undetermined == []
    truth = dl.parse_materials(json.loads((tmp_path / "default" / "truth.json").read_text())
                               ["materials"])
    errors = fitting.relative_errors(result, truth)
    assert len(errors) == 20 and max(errors.values()) <= 1e-5
    assert json.loads((tmp_path / "result.json").read_text())["converged"]
    assert "worst relative error" in capsys.readouterr().out


@pytest.mark.slow
def test_fit_multi_light(tmp_path):
    out = _load("fit_multi_light").main(size=24, out=tmp_path)
    joint = out["joint"]
    assert joint.converged, joint.reason
    assert joint.undetermined == []
    errors = out["joint_errors"]
    assert any(".emission[" in k for k in errors) and any(".ambient[" in k for k in errors)
    assert max(errors.values()) <= 1e-5
    # View 0's lights carry no ambient: its ambient light is the global 0.2 on every pixel, so
    # emission and ambient enter only as emission + 0.2 * ambient, an exact null direction.
    first = out["first_view"]
    expected = {f"{m}.{f}[{c}]" for m in ("glow", "tile") for f in ("ambient", "emission")
                for c in "rgb"}
    assert set(out["first_view_undetermined"]) == expected
    assert all(np.isnan(first.std_errors[m]["emission"]).all() for m in ("glow", "tile"))
    assert max(out["first_view_errors"].values()) <= 1e-5  # the determined ones


@pytest.mark.slow
def test_fit_own_mesh(tmp_path):
    example = _load("fit_own_mesh")
    out = example.main(size=32, out=tmp_path / "synthetic")
    result = out["result"]
    assert result.converged, result.reason
    # A 16-bit PNG target: quantization, not the solver, limits the recovery.
    assert max(out["errors"].values()) <= 1e-3
    target = dl.read_image(out["target"])
    assert target.bits == 16 and not target.is_float and np.any(target.pixels >= 1.0)
    # The same files through the "your own files" path: --scene and --target.
    args = example._parse_args(["--scene", str(out["scene"]), "--target", str(out["target"]),
                                "--out", str(tmp_path / "own")])
    again = example.main(**args)["result"]
    assert again.converged
    for field in ("diffuse", "specular"):
        np.testing.assert_allclose(getattr(again.materials["paint"], field),
                                   getattr(result.materials["paint"], field), rtol=1e-6)
    assert (tmp_path / "own" / "fit.png").is_file()


@pytest.mark.slow
def test_inspect_identifiability(tmp_path):
    out = _load("inspect_identifiability").main(size=32, out=tmp_path)
    clean, noisy = out["clean"], out["noisy"]
    assert clean.converged, clean.reason
    assert noisy.converged, noisy.reason
    for result in (clean, noisy):
        assert result.undetermined
        involved = _involved(result)
        for m in ("clay", "glaze"):
            for c in "rgb":
                assert {f"{m}.emission[{c}]", f"{m}.ambient[{c}]"} <= involved
    assert len(clean.identifiability.singular_values) == len(out["names"])
    ratios = out["std_error_ratio"]
    assert ratios and all(r > 100 for r in ratios.values())
    assert out["max_z"] < 4.0
