"""Whether the texels a textured fit reports determined are right: on exact (float64)
targets of the textured preset's sheet, per case the texel values reported with a standard
error, how many of them are off by more than 1e-6 relative, the worst of them, and the fit's
seconds. Prints a Markdown table (BENCHMARKS.md's "Determined texels").

Run: `python benchmarks/determined_texels.py [--cases small|large|all]` (`small`, the
default: the first three; `large`: 1024² from eight 512² views, some 15 to 30 minutes and
12 GB on two cores).
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import data_synth
import difflight as dl
import fitting


# (texture side, views, view side): the preset itself, and textures twice as fine as the
# views seen from eight of them (one pixel per texel per view, texels along the seam the
# repeat wrap joins read by few).
CASES = ((256, 4, 256), (128, 8, 64), (512, 8, 256))
LARGE = (1024, 8, 512)


def run_case(side: int, views: int, view: int, folder: Path) -> dict:
    scene = data_synth.more_views(data_synth.preset_scene("textured", size=(view, view)), views)
    folder = data_synth.write_dataset(
        scene, folder, preset="textured",
        extra_files=data_synth.preset_files("textured", size=(side, side)))
    with jax.enable_x64(True):
        exact = [np.asarray(t) for t in dl.load_scene(folder / "scene.json").render()]
    start = time.perf_counter()
    result = fitting.fit(data_synth.neutral_scene(folder / "scene.json"), exact)
    seconds = time.perf_counter() - start
    truth = data_synth.load_truth_textures([folder / "view0.exr"])["print"]
    row = {"case": f"{side}² from {views} views at {view}²", "seconds": seconds,
           "converged": result.converged, "timings": result.timings}
    for field, fitted in result.textures["print"].items():
        determined = np.isfinite(fitted.std_errors)
        error = (np.abs(np.asarray(fitted.texture.texels) - truth[field])
                 / np.maximum(np.abs(truth[field]), 1e-12))
        row[field] = (int(determined.sum()), determined.size, int((error[determined] > 1e-6).sum()),
                      float(error[determined].max()))
    return row


def render(rows: list[dict]) -> str:
    lines = ["| case | field | determined values | off by > 1e-6 | worst relative error | fit s |",
             "|---|---|---|---|---|---|"]
    for row in rows:
        for field in ("diffuse", "specular"):
            determined, size, wrong, worst = row[field]
            lines.append(f"| {row['case']}{'' if row['converged'] else ' (not converged)'} | "
                         f"{field} | {determined:,} of {size:,} | {wrong} | {worst:.2g} | "
                         f"{row['seconds']:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", choices=("small", "large", "all"), default="small",
                        help="small: 256² to 512² (default); large: 1024² from eight 512² views")
    args = parser.parse_args(argv)
    cases = {"small": CASES, "large": (LARGE,), "all": CASES + (LARGE,)}[args.cases]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, case in enumerate(cases):
            rows.append(run_case(*case, Path(tmp) / f"case{k}"))
            stages = ", ".join(f"{stage} {seconds:.1f}"
                               for stage, seconds in rows[-1]["timings"].items())
            print(f"{rows[-1]['case']}: {rows[-1]['seconds']:.0f} s ({stages})", file=sys.stderr)
    print(render(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
