"""Fitting a user's own photo: no silent wrong answers. Integer arrays are refused (they are
sRGB codes, not radiance), a float target clipped at its maximum is recognised and its
clipped values left out, a material no pixel shows is said to be left unfitted."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest
import trimesh
from helpers import dataset, problem

import data_synth
import difflight as dl
import fitting
from data_synth._meshes import obj_text
from fitting._cli import main


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int64, bool])
def test_integer_arrays_are_refused(dtype):
    scene, targets, _, _ = problem("default", (24, 24))
    codes = np.clip(np.asarray(targets[0]) * 255, 0, 255).astype(dtype)
    with pytest.raises(dl.InputError, match=f"views\\[0\\] target: a {np.dtype(dtype)} array "
                       "is not linear radiance: read the image with difflight.read_image"):
        fitting.fit(scene, [codes])


def _clipped_target():
    """The saturated preset's truth rendered in float64, clipped at 1 as a camera would,
    and the neutral scene."""
    folder = dataset("saturated", (48, 48))
    truth_scene = dl.load_scene(folder / "scene.json")
    with jax.enable_x64(True):
        radiance = np.asarray(truth_scene.render()[0])
    clipped = np.minimum(radiance, 1.0)
    return data_synth.neutral_scene(folder / "scene.json"), clipped, folder, radiance


def test_a_clipped_float_target_is_recognised():
    scene, clipped, folder, radiance = _clipped_target()
    covered = scene.gbuffers()[0].mask
    assert np.count_nonzero(radiance[covered] >= 1.0) > 50  # really clipped
    result = fitting.fit(scene, [clipped])
    truth = data_synth.load_truth([folder / "view0.exr"])
    worst = max(fitting.relative_errors(result, truth).values())
    assert result.converged and worst < 1e-5, (result.reason, worst)
    assert any("sit at exactly its maximum 1" in note for note in result.notes), result.notes
    # Asked to keep every value, the fit reads the plateau as radiance: no note.
    kept = fitting.fit(scene, [clipped], clip_level=np.inf)
    assert not kept.notes
    assert max(fitting.relative_errors(kept, truth).values()) > 1e-3


def test_an_unclipped_render_has_no_plateau():
    scene, targets, _, _ = problem("default", (24, 24))
    assert not fitting.fit(scene, targets, max_steps=3).notes


def test_a_material_no_pixel_shows_is_reported(tmp_path):
    folder = dataset("default", (24, 24))
    data = json.loads((folder / "scene.json").read_text())
    data["materials"]["spare"] = dict(data_synth.NEUTRAL)
    for view in data["views"]:
        view["target"] = str(folder / view["target"])
    (tmp_path / "scene.json").write_text(json.dumps(data))
    result = fitting.fit(dl.load_scene(tmp_path / "scene.json"), max_steps=3)
    assert any("spare: no pixel of any view shows them" in n for n in result.notes)
    assert "spare" not in result.std_errors
    assert result.to_dict()["notes"] == result.notes


@pytest.mark.slow
def test_the_cli_takes_clip_level_and_prints_notes(tmp_path):
    scene, clipped, folder, _ = _clipped_target()
    dl.write_image(tmp_path / "clipped.exr", clipped.astype(np.float32))
    neutral = json.loads((folder / "scene.json").read_text())
    neutral["materials"] = {k: dict(data_synth.NEUTRAL) for k in neutral["materials"]}
    (tmp_path / "neutral.json").write_text(json.dumps(neutral))
    run = lambda *extra: subprocess.run(
        [sys.executable, "-m", "fitting._cli", "fit", "neutral.json", "--target", "clipped.exr",
         "-o", "r.json", *extra], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    done = run()
    assert done.returncode == 0, done.stderr[-1000:]
    assert "note: clipped.exr:" in done.stdout and "exactly its maximum 1" in done.stdout
    assert json.loads((tmp_path / "r.json").read_text())["notes"]
    done = run("--clip-level", "inf")
    assert "note:" not in done.stdout
    done = run("--clip-level", "0")
    assert done.returncode == 2 and "clip_level: must be > 0" in done.stderr


@pytest.mark.parametrize("method", ["varpro", "joint"])
def test_shininess_zero_converges_like_any_other(tmp_path, method):
    """GL's 0^0 = 1: a specular colour without a lobe. The multi-start tries it (as the
    lower end of the log-shininess), so the fit converges at once instead of crawling toward
    log 0 for hundreds of steps, and the shininess gets a standard error (absolute units
    below 1)."""
    data = data_synth.preset_scene("default", size=(32, 32))
    data["materials"]["clay"]["shininess"] = 0.0
    folder = data_synth.write_dataset(data, tmp_path / "s0")
    result = fitting.fit(data_synth.neutral_scene(folder / "scene.json"), method=method)
    errors = fitting.relative_errors(result, data_synth.load_truth([folder / "view0.exr"]))
    assert result.converged and result.iterations < 30, (result.reason, result.iterations)
    assert max(errors.values()) < 1e-5
    assert result.materials["clay"].shininess < 1e-6
    assert np.isfinite(result.std_errors["clay"]["shininess"]) and not result.undetermined


def test_pixels_used_and_left_out_are_counted_per_view():
    scene, targets, _, _ = problem("default", (24, 24))
    mask = scene.gbuffers()[0].mask
    weights = np.ones(mask.shape)
    weights[:, :12] = 0.0  # the left half left out
    result = fitting.fit(scene, targets, weights=[weights], max_steps=2)
    (counts,) = result.pixels
    assert counts["frame"] == 24 * 24 and counts["covered"] == int(mask.sum())
    assert counts["values"] == 3 * counts["covered"]
    assert counts["masked_values"] == 3 * int(mask[:, :12].sum()) > 0
    assert counts["used_values"] == counts["values"] - counts["masked_values"]
    assert counts["clipped_values"] == 0 and counts["back_facing"] == 0
    assert result.to_dict()["pixels"] == result.pixels


def test_a_mesh_wound_backwards_is_noticed(tmp_path):
    """A mesh exported with clockwise faces shows its back faces everywhere: lit as front
    ones without two_sided, so the fit is told, in the user's terms, what to change."""
    ball = trimesh.creation.icosphere(subdivisions=2)
    (tmp_path / "inside_out.obj").write_text(obj_text(ball.vertices, ball.faces[:, ::-1]))
    data = {"camera": {"eye": [0, 0, 4], "look_at": [0, 0, 0], "width": 24, "height": 24},
            "objects": [{"mesh": {"file": "inside_out.obj"}, "material": "clay"}],
            "materials": {"clay": {"diffuse": [0.6, 0.4, 0.3]}},
            "lights": [{"type": "directional", "direction": [0, 0, -1]}]}
    (tmp_path / "scene.json").write_text(json.dumps(data))
    scene = dl.load_scene(tmp_path / "scene.json")
    with jax.enable_x64(True):
        target = np.asarray(scene.render()[0]) + 0.05
    result = fitting.fit(scene, [target], free=("diffuse",), max_steps=3)
    assert result.pixels[0]["back_facing"] == result.pixels[0]["covered"]
    assert any("100% of the covered pixels show back faces" in n and "two_sided" in n
               for n in result.notes), result.notes


def test_a_lobe_without_highlight_gets_one_verdict(tmp_path):
    """A fitted specular of 0 shows no highlight: its shininess moves nothing, and a
    positive specular with a lobe narrow enough to miss every pixel renders the same. The
    lobe's specular and shininess are undetermined together, for every channel, in one
    plain combination (not some channels determined, nor zero columns mixed into others)."""
    data = data_synth.preset_scene("default", size=(32, 32))
    data["materials"]["clay"]["specular"] = [0.0, 0.0, 0.0]
    folder = data_synth.write_dataset(data, tmp_path / "no-lobe")
    result = fitting.fit(data_synth.neutral_scene(folder / "scene.json"))
    clay = result.std_errors["clay"]
    assert np.all(np.isnan(clay["specular"])) and np.isnan(clay["shininess"])
    assert np.all(np.isfinite(clay["diffuse"])) and np.all(np.isfinite(clay["ambient"]))
    (lobe,) = [u for u in result.undetermined if "clay.shininess" in u["parameters"]]
    assert sorted(lobe["parameters"]) == ["clay.shininess", "clay.specular[b]",
                                          "clay.specular[g]", "clay.specular[r]"]
    assert "no highlight in view" in lobe["description"]
    assert all(set(u["parameters"]) == set(lobe["parameters"]) or
               not set(u["parameters"]) & set(lobe["parameters"]) for u in result.undetermined)


def test_cli_options_match_the_api(tmp_path, capsys):
    """--init neutral starts from the neutral guess (a synth folder's scene holds the truth),
    --free NAME:FIELDS frees per material, --free-lights frees light colours, --mask leaves
    pixels out, and a JPEG photo is a target (8-bit sRGB, its top code clipped)."""
    from fitting._cli import main

    folder = dataset("default", (24, 24))
    scene = folder / "scene.json"
    out = tmp_path / "r.json"
    assert main(["fit", str(scene), "-o", str(out), "--init", "neutral", "--max-steps",
                 "1", "--method", "joint", "--free", "clay:diffuse",
                 "--free", "glaze:diffuse,specular"]) == 1  # one step does not converge
    report = json.loads(out.read_text())
    assert set(report["std_errors"]["clay"]) == {"diffuse"}
    assert set(report["std_errors"]["glaze"]) == {"diffuse", "specular"}
    assert report["iterations"] == 1  # from the neutral guess, not the truth
    assert report["materials"]["clay"]["diffuse"] != json.loads(scene.read_text())[
        "materials"]["clay"]["diffuse"]
    assert main(["fit", str(scene), "-o", str(out), "--free", "diffuse", "--free-lights",
                 "diffuse", "--max-steps", "2"]) in (0, 1)
    assert json.loads(out.read_text())["light_colors"]
    mask = np.ones((24, 24, 3), np.float32)
    mask[:12] = 0.0
    dl.write_image(tmp_path / "mask.png", mask, bits=8)
    assert main(["fit", str(scene), "-o", str(out), "--mask", str(tmp_path / "mask.png"),
                 "--max-steps", "2"]) in (0, 1)
    (counts,) = json.loads(out.read_text())["pixels"]
    covered_top = int(dl.load_scene(scene).gbuffers()[0].mask[:12].sum())
    assert counts["masked_values"] == 3 * covered_top > 0
    # A JPEG photo (written by OpenImageIO from the 8-bit preview) is read as a target.
    import OpenImageIO as oiio
    preview = oiio.ImageBuf(str(folder / "view0.png"))
    assert preview.write(str(tmp_path / "photo.jpg"))
    assert main(["fit", str(scene), "--target", str(tmp_path / "photo.jpg"), "-o", str(out),
                 "--max-steps", "2"]) in (0, 1)
    capsys.readouterr()
    assert main(["fit", str(scene), "-o", str(out), "--free", "clay:diffuse",
                 "--free", "specular"]) == 2
    assert "--free: give FIELDS for every material, or NAME:FIELDS" in capsys.readouterr().err


def test_materials_and_lights_print_their_values():
    assert repr(dl.Material(diffuse=(0.5, 0.25, 0.125), shininess=40.0)) == (
        "Material(ambient=[0.2, 0.2, 0.2], diffuse=[0.5  , 0.25 , 0.125], specular=[0., 0., 0.], "
        "emission=[0., 0., 0.], shininess=40)")
    assert "position=[1., 2., 3.]" in repr(dl.PointLight(position=(1.0, 2.0, 3.0)))
    assert "cutoff_deg=30" in repr(dl.SpotLight(position=(0.0, 0.0, 1.0),
                                                direction=(0.0, 0.0, -1.0), cutoff_deg=30.0))
    stack = dl.stack_materials([dl.Material(), dl.Material()])
    assert "\n" not in repr(stack) and "shininess=[0., 0.]" in repr(stack)


def test_a_failed_fit_says_what_is_wrong_in_the_users_terms(tmp_path):
    """A target taken from a camera a little off the scene's: the residual sits on the
    silhouettes, and the report says the camera or mesh is misregistered. A step limit is
    said as such, with what to change."""
    folder = dataset("default", (48, 48))
    data = json.loads((folder / "scene.json").read_text())
    shifted = json.loads(json.dumps(data))
    for view in shifted["views"]:
        view.pop("target", None)
    shifted["camera"]["eye"][0] += 0.06
    shifted["camera"]["look_at"][0] += 0.06
    with jax.enable_x64(True):
        target = np.asarray(dl.parse_scene(shifted, folder=folder).render()[0])
    scene = data_synth.neutral_scene(folder / "scene.json")
    result = fitting.fit(scene, [target], noise_sigma=1e-3)
    assert not result.converged
    assert any("larger on silhouette pixels than inside: the camera or the mesh is likely "
               "misregistered" in n for n in result.notes), result.notes
    short = fitting.fit(scene, max_steps=1, method="joint")
    assert short.reason.startswith("the step limit (1 steps) was reached while the "
                                   "parameters were still moving: a Gauss-Newton step from "
                                   "where it stopped changes "), short.reason
    assert short.reason.endswith("raise max_steps (--max-steps), or start closer (init, "
                                 "--init)")


def test_step_limit_measures_how_far_the_parameters_would_still_move():
    """On a linear residual `r = theta - truth` (R = I, gradient = r) the Gauss-Newton step is
    exactly the way to the truth: the reason names the parameter that would move and by how
    much; a point at the truth has settled; an undetermined direction does not move."""
    from fitting._analysis import _step_limit_reason

    names = ["a.shininess", "a.diffuse[r]", "a.diffuse[g]"]
    theta = np.array([10.0, 0.5, 0.25])
    truth = np.array([12.0, 0.5, 0.25])
    blocks = [(np.arange(3), np.eye(3))]
    moving = _step_limit_reason(7, names, theta, blocks, theta - truth)
    assert "still moving" in moving and "changes a.shininess by +2 (now 10):" in moving, moving
    assert "diffuse" not in moving
    settled = _step_limit_reason(7, names, truth, blocks, np.zeros(3))
    assert "moves no parameter by more than 1e-06 relative" in settled, settled
    # diffuse[g]'s column is zero (undetermined): a gradient along it moves nothing.
    rank_deficient = [(np.arange(3), np.diag([1.0, 1.0, 0.0]))]
    assert "moves no parameter" in _step_limit_reason(
        7, names, truth, rank_deficient, np.array([0.0, 0.0, 5.0]))


def _magenta(image: np.ndarray) -> int:
    return int(np.count_nonzero((image[..., 0] > 0.9) & (image[..., 1] < 0.1)
                                & (image[..., 2] > 0.9)))


def test_fit_picture_marks_the_pixels_left_out(tmp_path):
    """`--plot`: the left-out (clipped) pixels of the target are magenta in the picture, and
    a picture of a fit that leaves none out has none; `--convergence` with a truth beside
    the target plots the parameter error by step, from parameter values per step that end
    at the fitted ones."""
    folder = dataset("default", (48, 48))
    scene = data_synth.neutral_scene(folder / "scene.json")
    result = fitting.fit(scene, history=True)
    assert result.converged
    final = np.concatenate([np.atleast_1d(np.asarray(getattr(result.materials[n.split(".")[0]],
                                                             n.split(".")[1].split("[")[0])))
                            [["rgb".index(n[-2])] if n.endswith("]") else [0]]
                            for n in result.identifiability.names])
    np.testing.assert_allclose(result.iterates[-1], final, rtol=1e-9, atol=1e-12)
    clean = tmp_path / "clean.png"
    target = dl.read_image(folder / "view0.exr")
    fitting.comparison_plot(target.pixels, target.pixels, clean,
                            pixel_use=result.pixel_use[0])
    assert _magenta(dl.read_image(clean, encoding="linear").pixels) == 0
    assert set(np.unique(result.pixel_use[0])) == {0, 1}
    clipped = np.minimum(target.pixels, 0.3)  # a plateau: every value at 0.3 is left out
    out = tmp_path / "clipped.json"
    dl.write_image(tmp_path / "t.exr", clipped)
    rc = main(["fit", str(folder / "scene.json"), "--target", str(tmp_path / "t.exr"),
               "-o", str(out), "--clip-level", "0.3", "--plot", str(tmp_path / "fit.png"),
               "--convergence", str(tmp_path / "c.png")])
    assert rc in (0, 1)
    saved = json.loads(out.read_text())
    (counts,) = saved["pixels"]
    assert counts["clipped_values"] > 50
    # Each covered value is counted once: used, clipped or masked.
    assert (counts["used_values"] + counts["clipped_values"] + counts["masked_values"]
            == counts["values"] == 3 * counts["covered"])
    assert _magenta(dl.read_image(tmp_path / "fit.png", encoding="linear").pixels) > 50
    assert (tmp_path / "c.png").stat().st_size > 10_000
