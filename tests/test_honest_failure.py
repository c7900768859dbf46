"""Honest failure: a fit that did not work says so, with the reason, and the CLI exits 1.

Covered: a step limit (`--max-steps 2`), a diverging solve (Gauss-Newton on a rank-deficient
problem; a gradient descent with a huge step), and a fit whose residual is far above the stated
noise level (emission fixed at a wrong value, `--noise-sigma 0.001`). The converse too: a poor
starting shininess (100x too high or too low) still converges to the truth.

All fits use the `default` preset at 32x32 (as `test_statistics.py` does), so most of them
share one compiled solver.
"""

import json
from pathlib import Path

import jax
import optimistix as optx
import pytest
from helpers import dataset, problem

import difflight as dl
import fitting
from data_synth import NEUTRAL
from fitting._cli import main


SIZE = (32, 32)


def _scene_json(tmp_path: Path, change=None, *, neutral=True) -> Path:
    """The preset's scene file, from a neutral start unless not `neutral`, after
    `change(data)`, written to `tmp_path`."""
    data = json.loads((dataset("default", SIZE) / "scene.json").read_text())
    if neutral:
        data["materials"] = {name: dict(NEUTRAL) for name in data["materials"]}
    if change is not None:
        change(data)
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(data))
    return path


def _target() -> Path:
    return dataset("default", SIZE) / "view0.exr"


def _fit_cli(capfd, scene: Path, target: Path, out: Path, *extra) -> tuple[int, str, str]:
    capfd.readouterr()
    rc = main(["fit", str(scene), "--target", str(target), "-o", str(out), *extra])
    out_text, err = capfd.readouterr()
    return rc, out_text, err


def _saved(out: Path) -> dict:
    assert out.is_file(), "the result of a failed fit is still written, marked as failed"
    return json.loads(out.read_text())


@pytest.mark.slow
def test_step_limit_exits_1_with_reason(tmp_path, capfd):
    """`--max-steps 2` from a neutral start: exit 1, the reason on stderr, and the result file
    says `converged: false` with the same reason and 2 iterations."""
    out = tmp_path / "out.json"
    rc, _, err = _fit_cli(capfd, _scene_json(tmp_path), _target(), out, "--max-steps", "2")
    assert rc == 1, err
    assert "fit did not converge" in err and "step limit" in err, err
    saved = _saved(out)
    assert saved["converged"] is False
    assert "step limit" in saved["reason"]
    assert saved["iterations"] == 2


@pytest.mark.slow
def test_step_limit_api():
    """`fitting.fit(..., max_steps=2)`: not converged, the solver's reason, 2 iterations."""
    scene, exact, _, _ = problem("default", SIZE)
    result = fitting.fit(scene, exact, max_steps=2)
    assert not result.converged
    assert "step limit" in result.reason and result.message
    assert result.iterations == 2


def _without_attenuated_ambient(data):
    """Every pixel of a material then sees the same ambient light: emission and ambient are
    confounded, and the Jacobian is rank-deficient."""
    for light in data["lights"]:
        if light["type"] != "directional":
            light["ambient"] = [0.0, 0.0, 0.0]


@pytest.mark.slow
def test_diverging_solve_exits_1(tmp_path, capfd):
    """Gauss-Newton (float32) on a rank-deficient problem (emission free alongside ambient, no
    attenuated ambient) blows up: exit 1 with the solver's reason, `converged: false`."""
    truth = json.loads((dataset("default", SIZE) / "scene.json").read_text())
    _without_attenuated_ambient(truth)
    with jax.enable_x64(True):
        image = dl.parse_scene(truth).render()[0]
    target = tmp_path / "target.exr"
    dl.write_image(target, image)
    scene = _scene_json(tmp_path, _without_attenuated_ambient)
    out = tmp_path / "out.json"
    rc, _, err = _fit_cli(capfd, scene, target, out, "--solver", "gauss_newton", "--dtype",
                          "float32", "--free", "ambient,diffuse,specular,emission,shininess")
    assert rc == 1, err
    assert "fit did not converge" in err and "non-finite" in err, err
    saved = _saved(out)
    assert saved["converged"] is False and "non-finite" in saved["reason"]


@pytest.mark.slow
def test_diverging_solver_instance_reports_not_converged():
    """Gradient descent with a step of 1e3 diverges: `fit` returns `converged=False` with a
    reason (it does not raise)."""
    scene, exact, _, _ = problem("default", SIZE)
    solver = optx.GradientDescent(learning_rate=1e3, rtol=1e-8, atol=1e-8)
    result = fitting.fit(scene, exact, solver=solver, max_steps=100)
    assert not result.converged and result.reason


def _wrong_emission(data):
    # The truth is 0, and the default free set keeps emission fixed. (From the true start the
    # solver stops normally after ~90 steps; larger errors or a neutral start crawl to the
    # step limit, which would report that reason instead.)
    data["materials"]["clay"]["emission"] = [0.1, 0.1, 0.1]


@pytest.mark.slow
def test_residual_far_above_noise_exits_1(tmp_path, capfd):
    """Emission fixed 0.1 too high, `--noise-sigma 0.001`: the solver stops normally, but the
    residual (RMSE ~0.019) is far above 3 sigma, so exit 1 with that reason; the same fit with
    the right emission exits 0 (the check is not trivially failing)."""
    out = tmp_path / "out.json"
    rc, _, err = _fit_cli(capfd, _scene_json(tmp_path, _wrong_emission, neutral=False),
                          _target(), out, "--noise-sigma", "0.001", "--method", "joint")
    assert rc == 1, err
    assert "fit did not converge" in err and "far above the noise level" in err, err
    saved = _saved(out)
    assert saved["converged"] is False and "noise level" in saved["reason"]
    assert saved["rmse"] > 3 * 0.001

    rc, _, err = _fit_cli(capfd, _scene_json(tmp_path, neutral=False), _target(), out,
                          "--noise-sigma", "0.001")
    assert rc == 0, err
    assert _saved(out)["converged"] is True


@pytest.mark.slow
def test_residual_far_above_noise_api():
    """The same through `fitting.fit`: not converged, reason names the noise level."""
    data = json.loads((dataset("default", SIZE) / "scene.json").read_text())
    _wrong_emission(data)
    _, exact, _, _ = problem("default", SIZE)
    # The joint LM, which stops normally here: variable projection puts ambient below zero
    # to make up for the emission, and its polish crawls to the step limit (also "not
    # converged", for another reason).
    result = fitting.fit(dl.parse_scene(data), exact, noise_sigma=0.001, method="joint")
    assert result.result == optx.RESULTS.successful  # the solver itself stopped normally
    assert not result.converged and "far above the noise level" in result.reason


@pytest.mark.slow
@pytest.mark.parametrize("size,factor", [
    # Without the multi-start this case stopped at shininess 15000 (its lobe on no pixel,
    # d/ds = 0) reporting converged=True with the colours 100% off.
    pytest.param((32, 32), 100.0, id="32x32-100x too high"),
    pytest.param((32, 32), 0.01, id="32x32-100x too low"),
    pytest.param((48, 48), 100.0, id="48x48-100x too high"),
    pytest.param((48, 48), 0.01, id="48x48-100x too low"),
])
def test_poor_starting_shininess_still_converges(size, factor):
    """Neutral colours and every shininess 100x off the truth (4000 / 15000 or 0.4 / 1.5 for
    truths 40 / 150): the noise-free float64 fit converges and recovers every determined
    parameter to 1e-6 relative."""
    _, exact, _, truth = problem("default", size)
    data = json.loads((dataset("default", size) / "scene.json").read_text())
    data["materials"] = {
        name: dict(NEUTRAL, shininess=m["shininess"] * factor)
        for name, m in data["materials"].items()
    }
    result = fitting.fit(dl.parse_scene(data), exact)
    assert result.converged, result.reason
    errors = fitting.relative_errors(result, truth)
    assert errors and max(errors.values()) <= 1e-6, max(errors.items(), key=lambda kv: kv[1])


@pytest.mark.slow
def test_stuck_shininess_is_flagged_given_the_noise_level():
    """Without the multi-start the 32x32 fit from 100x too high a shininess gets stuck; it
    is then reported as not converged once the noise level is known: its residual is far
    above a stated noise_sigma of 1e-4."""
    _, exact, _, _ = problem("default", SIZE)
    data = json.loads((dataset("default", SIZE) / "scene.json").read_text())
    data["materials"] = {name: dict(NEUTRAL, shininess=m["shininess"] * 100.0)
                         for name, m in data["materials"].items()}
    result = fitting.fit(dl.parse_scene(data), exact, noise_sigma=1e-4, multistart=False)
    assert not result.converged and "far above the noise level" in result.reason
