"""Time `rasterize` on a ~100k-face torus at 512x512: embree cast vs. barycentrics + normals.

Run: `python examples/bench_raster.py`. Prints the median of 5 warm runs; the first call, which
also builds embree's BVH (cached on the mesh afterwards), is reported separately.
"""

import statistics
import time

from difflight._camera import Camera
from difflight._raster import RasterObject, primitive_mesh, rasterize


def _median_seconds(fn, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(size=512, major_sections=320, minor_sections=160, repeats=5):
    # 2 * 320 * 160 = 102,400 faces.
    mesh = primitive_mesh(
        "torus",
        dict(
            major_radius=1.0,
            minor_radius=0.4,
            major_sections=major_sections,
            minor_sections=minor_sections,
        ),
    )
    camera = Camera(eye=(0.0, 2.5, 3.0), width=size, height=size, fov_y_deg=40.0)
    objects = [RasterObject(mesh, material=0)]
    origins, directions = camera.rays()

    start = time.perf_counter()
    gbuffer = rasterize(objects, camera)
    first = time.perf_counter() - start
    total = _median_seconds(lambda: rasterize(objects, camera), repeats)
    # The same cast `rasterize` makes, on the same (now warm) embree scene.
    cast = _median_seconds(
        lambda: mesh.ray.intersects_id(
            origins, directions, multiple_hits=False, return_locations=True
        ),
        repeats,
    )
    hits = int(gbuffer.mask.sum())
    print(f"{len(mesh.faces)} faces, {size}x{size} pixels, {hits} hits")
    print(f"first call (incl. BVH build): {1e3 * first:7.1f} ms")
    print(f"rasterize, median of {repeats}:    {1e3 * total:7.1f} ms")
    print(f"  embree cast + float64 plane:  {1e3 * cast:7.1f} ms")
    print(f"  barycentrics + normals + fill:{1e3 * (total - cast):7.1f} ms")
    return total, cast


if __name__ == "__main__":
    main()
