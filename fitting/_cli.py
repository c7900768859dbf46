"""The `difflight` command line: render, synth, fit, bench and demo.

Bad input exits with status 2 and one line on stderr naming the file and field; a fit that does
not converge exits with status 1 and its reason.
"""

import argparse
import sys
from pathlib import Path

import difflight as dl


def _output_paths(out: Path, count: int) -> list[Path]:
    if count == 1:
        return [out]
    return [out.with_name(f"{out.stem}_{i}{out.suffix}") for i in range(count)]


def _check_output(path: Path) -> None:
    if path.suffix.lower() not in dl.SUPPORTED_EXTENSIONS:
        raise dl.InputError(
            f"{path}: unsupported output format '{path.suffix}' "
            f"(use one of {', '.join(dl.SUPPORTED_EXTENSIONS)})"
        )
    if not path.parent.is_dir():
        raise dl.InputError(f"{path}: output folder {path.parent} does not exist")


def _render(args) -> int:
    out = Path(args.output)
    _check_output(out)
    scene = dl.load_scene(args.scene)
    images = scene.render()
    paths = _output_paths(out, len(images))
    for path, image in zip(paths, images):
        dl.write_image(path, image)
        print(f"wrote {path}")
    return 0


def _demo(args) -> int:
    from ._demo import run_demo

    return run_demo(Path(args.out))


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="difflight", description="Differentiable GL Phong lighting: render and fit materials."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("render", help="render a scene file's views to images")
    p.add_argument("scene", help="scene JSON file")
    p.add_argument("-o", "--output", required=True, help="output image (.exr .hdr .tif .png)")
    p.set_defaults(run=_render)

    p = sub.add_parser("demo", help="the main job on the built-in default scene")
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.set_defaults(run=_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return args.run(args)
    except dl.InputError as e:
        print(f"difflight: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
