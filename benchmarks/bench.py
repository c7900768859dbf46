"""The benchmark behind `difflight bench` (and `make bench`): run time against error for every
solver, the cost floor, and `fit_many` throughput; public names of difflight, fitting and
data_synth only (and, for the Adam baseline on texels, the textured fit's documented internal
interface, `fitting._texels`).

Run: `python benchmarks/bench.py [--quick] [--out bench_out] [--runs 5]`; one section alone:
`python benchmarks/bench.py ttr|textures|textured-process|many-materials`.

Each (preset, size) runs in its own process so its peak memory is its own. Per solver the fit
is compiled once and run `runs` times (the median is reported); a separate run with the
optimistix `verbose` callback records every iterate, whose parameter error gives the time to
reach each accuracy as (steps needed) x (median time per step). The "naive" row is what most
users write: the unstaged full-frame Phong model driven by Adam in a `lax.scan`, at the best
learning rate of a small sweep.
"""

import argparse
import dataclasses
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

import data_synth
import difflight as dl
import fitting
from fitting import DEFAULT_FREE, SKIPS, build_problem, make_solver, residuals


SOLVERS = ("lm", "gauss_newton", "dogleg", "varpro", "bfgs", "lbfgs", "adam")
LEVELS = (1e-2, 1e-4, 1e-6)
ADAM_RATES = (0.01, 0.03, 0.1, 0.3)
# Adam on the texels: its learning-rate sweep at the smaller texture sizes.
TEXEL_ADAM_RATES = (1e-3, 3e-3, 1e-2, 3e-2)


def _median_ms(fn, runs: int) -> float:
    return _paired_ms([fn], runs)[0]


def _paired_ms(fns, rounds: int) -> list[float]:
    """Median ms of each of `fns`, timed in alternation (round-robin) so that the machine's
    drifting load falls on all of them alike: for comparisons within one table row."""
    for fn in fns:
        jax.block_until_ready(fn())
    times = [[] for _ in fns]
    for _ in range(rounds):
        for fn, t in zip(fns, times):
            start = time.perf_counter()
            jax.block_until_ready(fn())
            t.append(time.perf_counter() - start)
    return [1e3 * float(np.median(t)) for t in times]


def _max_error(theta, problem, truth) -> float:
    """Worst relative error of physical values `theta` against the `truth` stack."""
    true = np.asarray(problem.free.values(truth, [v.light_colors for v in problem.views]))
    return float(np.max(np.abs(np.asarray(theta) - true) / np.maximum(np.abs(true), 1e-3)))


def _times_to_reach(errors, per_step_ms):
    out = {}
    for level in LEVELS:
        hit = next((k for k, e in enumerate(errors) if e <= level), None)
        out[level] = None if hit is None else (hit + 1) * per_step_ms
    return out


def _full_frame_residual(theta, args):
    """The unstaged model users write: every term recomputed over the whole frame each call."""
    samples, mask, target, lights, model, fixed, free = args
    materials, _ = free.assemble(fixed, (), theta)
    image = dl.shade_samples(samples, materials, lights, model)
    return jnp.where(mask[:, None], image - target, 0.0).reshape(-1)


def _bench_one(preset: str, size: int, runs: int, solvers) -> dict:
    folder = data_synth.write_preset(preset, Path(tempfile.mkdtemp()) / preset, size=(size, size))
    scene = data_synth.neutral_scene(folder / "scene.json")
    truth_scene = dl.load_scene(folder / "scene.json")
    truth = truth_scene.materials
    out = {"preset": preset, "size": size, "solvers": {}}
    with jax.enable_x64(True):
        targets = [np.asarray(t) for t in truth_scene.render()]
        problem = build_problem(scene, targets)
        y0 = problem.start()
        view = problem.views[0]
        out["pixels"] = int(view.target.shape[0])
        out["lights"] = int(view.terms.factor.shape[1])
        out["parameters"] = int(y0.size)
        pixel_lights = view.terms.factor.size
        x = jnp.linspace(-3.0, 0.0, pixel_lights)
        exp = jax.jit(jnp.exp)
        out["exp_floor_ms"] = _median_ms(lambda: exp(x), 50)
        res = jax.jit(residuals)
        out["residual_ms"] = _median_ms(lambda: res(y0, problem), 30)
        jac = jax.jit(jax.jacfwd(residuals))
        out["jacobian_ms"] = _median_ms(lambda: jac(y0, problem), 5)
        varpro = fitting.VariableProjection()
        args = eqx.filter_jit(varpro.prepare)(problem)
        s0 = varpro.start(problem, y0)
        outer = eqx.filter_jit(varpro.residual)
        out["varpro_residual_ms"] = _median_ms(lambda: outer(s0, args), 30)
        outer_jac = eqx.filter_jit(jax.jacfwd(varpro.residual))
        out["varpro_jacobian_ms"] = _median_ms(lambda: outer_jac(s0, args), 10)
        # The unstaged full-frame path: all pixels, geometry recomputed on every call.
        gbuffer = scene.gbuffers()[0]
        full = _full_frame(gbuffer, scene.views[0], targets[0], problem)
        full_res = eqx.filter_jit(_full_frame_residual)
        theta0 = problem.free.physical(y0)
        out["unstaged_residual_ms"] = _median_ms(lambda: full_res(theta0, full), 10)
        if preset == "default":
            out["skips"] = _bench_skips(scene, targets, gbuffers=scene.gbuffers())
        for name in solvers:
            out["solvers"][name] = _bench_solver(name, problem, y0, truth, runs)
        out["solvers"]["naive adam"] = _bench_naive(full, theta0, problem, truth)
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def _bench_skips(scene, targets, *, gbuffers) -> list[dict]:
    """Each static skip on against off, in a variant of the scene where it applies: the
    residual and Jacobian ms of the staged problem (`build_problem(skips=...)`)."""

    def variant(free, *, init=None, lights=None):
        s = scene
        if lights is not None:
            s = dataclasses.replace(s, views=tuple(
                dataclasses.replace(v, lights=lights(v.lights)) for v in s.views))
        return s, dict(free=free, init=init)

    zero_specular = eqx.tree_at(lambda m: m.specular, scene.materials,
                                jnp.zeros_like(scene.materials.specular))
    first_matte = lambda ls: (eqx.tree_at(lambda l: l.specular, ls[0], jnp.zeros(3)), *ls[1:])
    cases = [
        ("fixed_fields", "emission fixed at 0 (default free set)", variant(DEFAULT_FREE)),
        ("fixed_fields", "only diffuse and shininess free", variant(("diffuse", "shininess"))),
        ("fixed_lobe", "shininess fixed", variant(("ambient", "diffuse", "specular"))),
        ("zero_specular", "specular fixed at 0",
         variant(("ambient", "diffuse", "shininess"), init=zero_specular)),
        ("specular_lights", "1 of 3 lights without specular",
         variant(DEFAULT_FREE, lights=first_matte)),
    ]
    rows = []
    res, jac = jax.jit(residuals), jax.jit(jax.jacfwd(residuals))
    for skip, label, (s, kwargs) in cases:
        problems = [
            build_problem(s, targets, gbuffers=gbuffers, skips=skips, **kwargs)
            for skips in (SKIPS, tuple(k for k in SKIPS if k != skip))
        ]
        starts = [p.start() for p in problems]
        pairs = list(zip(starts, problems))
        rows.append({
            "skip": skip, "case": label,
            "residual_ms": _paired_ms([lambda a=a: res(*a) for a in pairs], 200),
            "jacobian_ms": _paired_ms([lambda a=a: jac(*a) for a in pairs], 30),
        })
    return rows


def _full_frame(gbuffer, view, target, problem):
    model = view.model
    h, w = gbuffer.shape
    normal = gbuffer.face_normal if model.shading == "flat" else gbuffer.normal
    axis = np.broadcast_to(view.camera.view_axis, (h * w, 3))
    samples = dl.Samples(
        position=jnp.asarray(gbuffer.position.reshape(-1, 3)),
        normal=jnp.asarray(normal.reshape(-1, 3)),
        view=jnp.asarray(gbuffer.view.reshape(-1, 3) if model.local_viewer else axis),
        front_facing=jnp.asarray(gbuffer.front_facing.reshape(-1)),
        material=jnp.asarray(np.maximum(gbuffer.material.reshape(-1), 0), jnp.int32),
        back_material=jnp.asarray(np.maximum(gbuffer.back_material.reshape(-1), 0), jnp.int32),
    )
    lights = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64)
                          if jnp.issubdtype(x.dtype, jnp.floating) else x, view.lights)
    return (samples, jnp.asarray(gbuffer.mask.reshape(-1)), jnp.asarray(target.reshape(-1, 3)),
            lights, model, problem.fixed, problem.free)


def _bench_solver(name, problem, y0, truth, runs):
    """One solver (or `varpro`: variable projection with LM) from the problem's own start:
    compile, median run, XLA memory, and the error of each iterate."""
    strategy = fitting.VariableProjection() if name == "varpro" else fitting.Joint()
    solver_name = "lm" if name == "varpro" else name
    max_steps = fitting.DEFAULT_MAX_STEPS[solver_name]
    kwargs = dict(rtol=1e-10, atol=1e-10)
    if name == "adam":
        kwargs |= dict(learning_rate=_best_adam_rate(problem, y0, truth, max_steps),
                       max_steps=max_steps)
    solver = make_solver(solver_name, **kwargs)
    first = fitting.solve(strategy, solver, y0, problem, max_steps=max_steps)
    seconds = [fitting.solve(strategy, solver, y0, problem, max_steps=max_steps).seconds
               for _ in range(runs)]
    run_ms = 1e3 * float(np.median(seconds))
    history = fitting.History()
    fitting.solve(strategy, solver, y0, problem, max_steps=max_steps, history=history)
    args = strategy.prepare(problem)
    theta_of = eqx.filter_jit(strategy.theta)
    errors = [_max_error(theta_of(jnp.asarray(y), args), problem, truth)
              for y in history.iterates]
    compiled = eqx.filter_jit(fitting.solve_problem).lower(
        strategy, solver, strategy.start(problem, y0), problem, max_steps).compile()
    memory = compiled.compiled.memory_analysis()  # through equinox's wrapper
    # The compiled fit's own footprint: its inputs (the staged problem), outputs and scratch.
    xla_mib = (memory.argument_size_in_bytes + memory.output_size_in_bytes
               + memory.temp_size_in_bytes - memory.alias_size_in_bytes) / 2**20
    steps = max(first.steps, 1)
    per_step = run_ms / steps
    r = fitting.residuals(problem.free.unconstrained(first.theta), problem)
    return {
        "compile_s": first.compile_seconds, "run_ms": run_ms, "xla_mib": xla_mib,
        "steps": steps, "final_error": _max_error(first.theta, problem, truth),
        "rmse": float(jnp.sqrt(jnp.mean(r**2))),
        "reach_ms": {str(k): v for k, v in _times_to_reach(errors, per_step).items()},
        "curve": [((k + 1) * per_step, e) for k, e in enumerate(errors)],
    }


def _best_adam_rate(problem, y0, truth, max_steps):
    best, best_error = ADAM_RATES[0], math.inf
    for rate in ADAM_RATES:
        solver = make_solver("adam", rtol=1e-10, atol=1e-10, learning_rate=rate,
                             max_steps=max_steps)
        solved = fitting.solve(fitting.Joint(), solver, y0, problem, max_steps=max_steps)
        error = _max_error(solved.theta, problem, truth)
        if error < best_error:
            best, best_error = rate, error
    return best


def _bench_naive(full, theta0, problem, truth, steps: int = 1000):
    """Adam on the unstaged full-frame model, colours raw (clipped at 0), a cosine schedule."""
    free = problem.free

    def loss(theta):
        r = _full_frame_residual(theta, full)
        return 0.5 * jnp.sum(r * r)

    def raw_to(params, color):
        return free.join({b: jnp.exp(p) if b == "shininess" else color(p)
                          for b, p in free.split(params).items()})

    def run(rate):
        optimizer = optax.adam(optax.cosine_decay_schedule(rate, steps))
        params = free.join({b: jnp.log(p) if b == "shininess" else p
                            for b, p in free.split(theta0).items()})

        def step(carry, _):
            params, state = carry
            physical = raw_to(params, lambda p: jnp.maximum(p, 0.0))
            grads = jax.grad(lambda p: loss(raw_to(p, lambda c: c)))(params)
            updates, state = optimizer.update(grads, state)
            return (optax.apply_updates(params, updates), state), physical

        (_, _), trajectory = jax.lax.scan(step, (params, optimizer.init(params)), None, steps)
        return trajectory

    best = None
    for rate in ADAM_RATES:
        compiled = jax.jit(run).lower(rate).compile()
        start = time.perf_counter()
        trajectory = jax.block_until_ready(compiled(rate))
        seconds = time.perf_counter() - start
        errors = [_max_error(trajectory[i], problem, truth) for i in range(0, steps, 10)]
        if best is None or errors[-1] < best[1][-1]:
            best = (rate, errors, seconds)
    rate, errors, seconds = best
    per_step = 1e3 * seconds / steps
    dense = [e for e in errors for _ in range(10)]
    return {
        "compile_s": math.nan, "run_ms": 1e3 * seconds, "steps": steps,
        "final_error": errors[-1], "rmse": math.nan, "learning_rate": rate,
        "reach_ms": {str(k): v for k, v in _times_to_reach(dense, per_step).items()},
        "curve": [((k + 1) * per_step, e) for k, e in enumerate(dense)],
    }


def _fmt_ms(x):
    return "never" if x is None else f"{x:.1f}"


def render_markdown(results: list[dict]) -> str:
    lines = ["| preset | size | solver | compile s | run ms (median) | steps | max rel error "
             "| RMSE | ms to 1e-2 | ms to 1e-4 | ms to 1e-6 | fit MiB |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        for name, s in r["solvers"].items():
            reach = s["reach_ms"]
            label = name + (f" (lr {s['learning_rate']})" if "learning_rate" in s else "")
            lines.append(
                f"| {r['preset']} | {r['size']}² | {label} | {s['compile_s']:.2f} | "
                f"{s['run_ms']:.1f} | {s['steps']} | {s['final_error']:.1e} | "
                f"{s['rmse']:.1e} | {_fmt_ms(reach['0.01'])} | {_fmt_ms(reach['0.0001'])} | "
                f"{_fmt_ms(reach['1e-06'])} | "
                f"{'–' if 'xla_mib' not in s else format(s['xla_mib'], '.0f')} |"
            )
    lines += ["", "| preset | size | pixels × lights | params | exp floor ms | staged residual ms "
              "(× floor) | staged Jacobian ms | varpro residual / Jacobian ms | unstaged "
              "full-frame residual ms (× staged) | peak RSS MiB |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        floor = r["exp_floor_ms"]
        lines.append(
            f"| {r['preset']} | {r['size']}² | {r['pixels']} × {r['lights']} | {r['parameters']} "
            f"| {floor:.3f} | {r['residual_ms']:.3f} ({r['residual_ms'] / floor:.1f}×) | "
            f"{r['jacobian_ms']:.2f} | {r['varpro_residual_ms']:.3f} / "
            f"{r['varpro_jacobian_ms']:.2f} | {r['unstaged_residual_ms']:.2f} "
            f"({r['unstaged_residual_ms'] / r['residual_ms']:.1f}×) | {r['peak_rss_mib']:.0f} |"
        )
    return "\n".join(lines + render_skips(results))


def render_skips(results: list[dict]) -> list[str]:
    """The skip table's lines (empty when no result measured the skips)."""
    lines = []
    skips = [(r, row) for r in results for row in r.get("skips", [])]
    if skips:
        lines += ["", "| size | skip | applies to | residual ms on / off (gain) | Jacobian ms "
                  "on / off (gain) |", "|---|---|---|---|---|"]
        for r, row in skips:
            (on, off), (jon, joff) = row["residual_ms"], row["jacobian_ms"]
            cells = f"{on:.3f} / {off:.3f} ({off / on:.2f}×) | {jon:.2f} / {joff:.2f} " \
                    f"({joff / jon:.2f}×) "
            lines.append(f"| {r['size']}² | `{row['skip']}` | {row['case']} | {cells}|")
    return lines


def plot(results: list[dict], path: Path) -> None:
    from matplotlib.figure import Figure

    results = [r for r in results if "preset" in r]
    chosen = [r for r in results if r["preset"] == "default"] or results
    r = max(chosen, key=lambda r: r["size"] if r["size"] <= 256 else 0)
    fig = Figure(figsize=(7, 4.5))
    ax = fig.subplots()
    for name, s in r["solvers"].items():
        curve = np.array(s["curve"])
        if curve.size:
            ax.loglog(curve[:, 0], np.maximum(curve[:, 1], 1e-16), label=name)
    for level in LEVELS:
        ax.axhline(level, color="gray", lw=0.5, ls=":")
    ax.set_xlabel("milliseconds after compile")
    ax.set_ylabel("max relative parameter error")
    ax.set_title(f"{r['preset']} preset, {r['size']}×{r['size']}, float64, 2-core CPU")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def run_bench(*, quick: bool, out: Path, runs: int = 5) -> list[dict]:
    """Run every configuration in a child process each; write JSON, the table and the plot."""
    out.mkdir(parents=True, exist_ok=True)
    if quick:
        configs = [("default", 128), ("default", 256)]
        solvers = ("lm", "varpro", "adam")
    else:
        configs = [(p, s) for p in ("default", "glossy", "spot") for s in (128, 256, 512)]
        solvers = SOLVERS
    results = []
    for preset, size in configs:
        print(f"bench {preset} {size}x{size} ...", flush=True)
        results.append(_child(["child", preset, str(size), str(runs), ",".join(solvers)],
                              f"bench {preset} {size}", timeout=None))
        (out / "bench.json").write_text(json.dumps(results, indent=1))  # partial, as it goes
        print(render_markdown(results[-1:]).split("\n\n")[0], flush=True)
    table = render_markdown(results)
    print("bench time to result: 256², whole processes and in process ...", flush=True)
    ttr = run_time_to_result(size=256, repeats=1 if quick else 3)
    table = render_time_to_result(ttr, 256) + "\n\n" + table
    results.append({"time_to_result": ttr})
    if not quick:
        print("bench many materials: 2 to 128 at 192² ...", flush=True)
        materials = run_many_materials()
        table += "\n\n" + render_many_materials(materials)
        results.append({"many_materials": materials})
        print("bench fit_many: 64 random scenes, 1 and 2 devices ...", flush=True)
        many = run_many()
        table += "\n\n" + render_many(many)
        results.append({"fit_many": many})
    (out / "bench.json").write_text(json.dumps(results, indent=1))
    (out / "bench.md").write_text(table + "\n")
    plot(results, out / "error_vs_time.png")
    print(table)
    return results


PEERS = Path(__file__).resolve().parent / "peers"


def _ttr_case(size: int) -> Path:
    """The default preset (sphere + torus, two materials, three lights) at `size`², and its
    scene with every material at data_synth's neutral guess (`neutral.json`)."""
    folder = data_synth.write_preset("default", Path(tempfile.mkdtemp()) / "ttr",
                                     size=(size, size))
    data = json.loads((folder / "scene.json").read_text())
    data["materials"] = {name: dict(data_synth.NEUTRAL) for name in data["materials"]}
    (folder / "neutral.json").write_text(json.dumps(data, indent=1))
    return folder


def _truth_error(result_json: dict, folder: Path) -> float:
    """Worst relative error of a result file's free parameters against the truth."""
    truth = data_synth.load_truth([folder / "view0.exr"])
    worst = 0.0
    for name, fields in result_json["std_errors"].items():
        for field in fields:
            fit = np.atleast_1d(result_json["materials"][name][field])
            true = np.atleast_1d(np.asarray(getattr(truth[name], field)))
            worst = max(worst, float(np.max(np.abs(fit - true) / np.maximum(np.abs(true), 1e-3))))
    return worst


def _whole_process(cmd, folder: Path, env=None) -> tuple[float, dict]:
    """Wall seconds of one whole process, and what it reported (a result file's JSON or the
    peer's last line)."""
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=folder, timeout=900,
                          env=None if env is None else dict(os.environ, **env))
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"{cmd[:3]}: exit {done.returncode}: {done.stderr[-500:]}")
    if (folder / "r.json").exists():
        report = json.loads((folder / "r.json").read_text())
        (folder / "r.json").unlink()
        return wall, {"error": _truth_error(report, folder), "steps": report["iterations"],
                      "timings": report["timings"]}
    return wall, json.loads(done.stdout.strip().splitlines()[-1])


def _child(args: list[str], what: str, *, env: dict | None = None,
           timeout: float | None = 1800):
    """Run one section of this script in a fresh process (`env` added to this one's) and
    return the JSON of its last output line."""
    done = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True,
                          timeout=timeout, env=None if env is None else dict(os.environ, **env))
    if done.returncode != 0:
        raise RuntimeError(f"{what}: exit {done.returncode}: {done.stderr[-800:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def run_time_to_result(*, size: int = 256, repeats: int = 3) -> list[dict]:
    """What a user waits for: whole processes (`difflight fit` cold, with an empty
    compilation cache, and warm; the two peer scripts), medians of `repeats` rounds run in
    alternation; then, in one process, the in-process repeat and the after-compile solves."""
    folder = _ttr_case(size)
    fit = [str(Path(sys.executable).parent / "difflight"), "fit", "neutral.json", "-o", "r.json"]
    warm_cache = folder / "cache-warm"
    for extra in ([], ["--solver", "lm"]):  # populate the warm cache (not timed)
        _whole_process(fit + extra, folder, {"DIFFLIGHT_CACHE": str(warm_cache)})
    cases = {
        "difflight fit, cold (empty cache)": lambda i: _whole_process(
            fit, folder, {"DIFFLIGHT_CACHE": str(folder / f"cache-cold-{i}")}),
        "difflight fit, warm": lambda i: _whole_process(
            fit, folder, {"DIFFLIGHT_CACHE": str(warm_cache)}),
        "difflight fit --solver lm (joint), warm": lambda i: _whole_process(
            fit + ["--solver", "lm"], folder, {"DIFFLIGHT_CACHE": str(warm_cache)}),
        "peer: jitted unstaged model + jacfwd + scipy LM": lambda i: _whole_process(
            [sys.executable, str(PEERS / "scipy_lm.py"), "neutral.json"], folder),
        "peer: tuned optax Adam on the unstaged model": lambda i: _whole_process(
            [sys.executable, str(PEERS / "optax_adam.py"), "neutral.json"], folder),
    }
    rows = _alternated(cases, repeats)
    rows += _child(["ttr-inprocess", str(folder)], "time to result, in process",
                   env={"DIFFLIGHT_CACHE": "off"})
    large = _ttr_case(1024)
    for label in ("cold (empty cache)", "warm"):  # the same cache folder: filled, then read
        rows.append({"case": f"1024²: first fitting.fit in a fresh process, {label}"}
                    | _child(["ttr-first-fit", str(large)], "time to result, 1024²",
                             env={"DIFFLIGHT_CACHE": str(large / "cache")}))
    return rows


def _alternated(cases: dict, repeats: int) -> list[dict]:
    """Each of `cases` (name -> `case(i)` giving `(wall seconds, report)`) run `repeats`
    times, in alternation so that the machine's drifting load falls on all alike: a row
    per case with the median wall time and the report of its median run."""
    samples: dict[str, list] = {name: [] for name in cases}
    for i in range(repeats):
        for name, case in cases.items():
            samples[name].append(case(i))
    rows = []
    for name, runs in samples.items():
        walls = [w for w, _ in runs]
        median = runs[int(np.argsort(walls)[len(walls) // 2])][1]
        rows.append({"case": name, "wall_s": float(np.median(walls)), "runs": walls} | median)
    return rows


def run_textured_process(*, size: int = 256, repeats: int = 3) -> list[dict]:
    """What a user of textures waits for: the whole `difflight fit` process on the textured
    preset at `size`² from flat grey (`--init neutral`), cold (an empty cache each round)
    and warm (the cache an earlier run filled), medians of `repeats` rounds in alternation."""
    folder = data_synth.write_preset("textured", Path(tempfile.mkdtemp()) / "textured",
                                     size=(size, size))
    fit = [str(Path(sys.executable).parent / "difflight"), "fit", "scene.json", "--init",
           "neutral", "-o", "r.json"]
    warm_cache = folder / "cache-warm"
    _whole_process(fit, folder, {"DIFFLIGHT_CACHE": str(warm_cache)})  # fill it (not timed)
    return _alternated({
        "difflight fit --init neutral, cold (empty cache)": lambda i: _whole_process(
            fit, folder, {"DIFFLIGHT_CACHE": str(folder / f"cache-cold-{i}")}),
        "difflight fit --init neutral, warm": lambda i: _whole_process(
            fit, folder, {"DIFFLIGHT_CACHE": str(warm_cache)}),
    }, repeats)


def _ttr_first_fit(folder: Path) -> dict:
    """The first `fitting.fit` call of a process on a case folder (`_ttr_case`): its wall
    time from the loaded scene, and the result's stages."""
    scene = dl.load_scene(folder / "neutral.json")
    start = time.perf_counter()
    result = fitting.fit(scene)
    return {"wall_s": time.perf_counter() - start, "steps": result.iterations,
            "timings": result.timings}


def _ttr_inprocess(folder: Path, repeats: int = 5) -> list[dict]:
    """In one process: `fit` again on the same scene with another target (the truth's
    render with the colours 10% brighter), per method; each method's solve after compile;
    and `optimistix.least_squares` with LM on the unstaged model after compile."""
    import optimistix as optx

    sys.path.insert(0, str(PEERS))
    from common import load

    scene = dl.load_scene(folder / "neutral.json")
    truth = dl.load_scene(folder / "scene.json")
    brighter = eqx.tree_at(lambda m: (m.ambient, m.diffuse),
                           truth.materials, replace_fn=lambda x: 1.1 * x)
    with jax.enable_x64(True):
        other = [np.asarray(t) for t in truth.render(brighter)]
    rows = []
    for method in ("joint", "varpro"):  # "auto" is varpro here
        fitting.fit(scene, method=method)  # compile
        walls, results = [], []
        for i in range(repeats):
            targets = other if i % 2 else None
            start = time.perf_counter()
            results.append(fitting.fit(scene, targets, method=method))
            walls.append(time.perf_counter() - start)
        solve = [r.seconds for r in results]
        rows.append({"case": f"fitting.fit(method={method!r}) again in the process",
                     "wall_s": float(np.median(walls)), "runs": walls,
                     "steps": results[0].iterations,
                     "timings": {k: float(np.median([r.timings[k] for r in results]))
                                 for k in results[0].timings}})
        rows.append({"case": f"its solve after compile ({method})",
                     "wall_s": float(np.median(solve)), "runs": solve,
                     "steps": results[0].iterations})
    residual, theta0, error = load(str(folder / "neutral.json"))
    solver = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)
    run = jax.jit(lambda t: optx.least_squares(lambda y, _: residual(y), solver, t,
                                               max_steps=256, throw=False).value)
    theta = jax.block_until_ready(run(jnp.asarray(theta0)))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(run(jnp.asarray(theta0)))
        times.append(time.perf_counter() - start)
    rows.append({"case": "optimistix LM on the unstaged model, after compile",
                 "wall_s": float(np.median(times)), "runs": times,
                 "error": error(theta)})
    return rows


def render_time_to_result(rows: list[dict], size: int, scene: str = "default preset") -> str:
    lines = [f"| what the user runs ({size}², {scene}, neutral start) | wall s (median) | "
             "worst rel. error | steps | seconds by stage (median run) |", "|---|---|---|---|---|"]
    for r in rows:
        stages = ", ".join(f"{k} {v:.2f}" for k, v in r.get("timings", {}).items())
        error = f"{r['error']:.1e}" if "error" in r else "–"
        lines.append(f"| {r['case']} | {r['wall_s']:.3f} | {error} | {r.get('steps', '–')} | "
                     f"{stages or '–'} |")
    return "\n".join(lines)


def _grid_scene(materials: int, size: int) -> dict:
    """`materials` icospheres in a square grid, one material each, under a directional and a
    point light, seen by an orthographic camera that frames the grid (a scene-file dict)."""
    side = math.ceil(math.sqrt(materials))
    rng = np.random.default_rng(materials)
    objects, table = [], {}
    for i in range(materials):
        row, col = divmod(i, side)
        name = f"m{i}"
        table[name] = {"ambient": [0.1] * 3, "diffuse": rng.uniform(0.2, 0.8, 3).round(3).tolist(),
                       "specular": rng.uniform(0.2, 0.6, 3).round(3).tolist(),
                       "shininess": round(float(rng.uniform(10, 120)), 1)}
        objects.append({"mesh": {"primitive": "icosphere", "subdivisions": 3},
                        "scale": 0.45, "material": name,
                        "translate": [col - (side - 1) / 2, (side - 1) / 2 - row, 0.0]})
    return {
        "version": 1,
        "camera": {"eye": [0, 0, 10], "look_at": [0, 0, 0], "width": size, "height": size,
                   "projection": "orthographic", "ortho_height": float(side)},
        "objects": objects, "materials": table,
        "lights": [{"type": "directional", "direction": [-1, -1, -2]},
                   {"type": "point", "position": [side, side, 6], "attenuation": [1, 0.05, 0],
                    "specular": [0.8, 0.8, 0.8], "diffuse": [0.6, 0.6, 0.6]}],
    }


def _many_materials_one(materials: int, size: int, method: str) -> dict:
    """One fit of the grid scene in this (fresh) process, from the neutral guess."""
    folder = data_synth.write_dataset(_grid_scene(materials, size),
                                      Path(tempfile.mkdtemp()) / "grid")
    scene = data_synth.neutral_scene(folder / "scene.json")
    truth = data_synth.load_truth([folder / "view0.exr"])
    start = time.perf_counter()
    result = fitting.fit(scene, method=method)
    wall = time.perf_counter() - start
    errors = fitting.relative_errors(result, truth)
    return {"materials": materials, "size": size, "method": method, "wall_s": wall,
            "pixels": int(sum(np.count_nonzero(g.mask) for g in scene.gbuffers())),
            "steps": result.iterations, "error": max(errors.values()),
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "timings": result.timings}


def run_many_materials(*, sizes=(192, 512), counts=(2, 8, 32, 128)) -> list[dict]:
    """The many-materials case, each fit in its own process (it compiles its own), with
    the joint LM and with variable projection (the default here)."""
    rows = []
    for size in sizes:
        for count in counts:
            for method in ("joint", "varpro"):
                rows.append(_child(["materials", str(count), str(size), method],
                                   f"materials {count} {method}",
                                   env={"DIFFLIGHT_CACHE": "off"}))
                print(render_many_materials(rows[-1:]).splitlines()[-1], flush=True)
    return rows


def render_many_materials(rows: list[dict]) -> str:
    lines = ["| materials | size | covered px | method | fit call s | compile s | multi-start s "
             "| solve s | solve µs / px | steps | analysis s | worst rel. error | peak RSS MiB |",
             "|---" * 13 + "|"]
    for r in rows:
        t = r["timings"]
        lines.append(
            f"| {r['materials']} | {r['size']}² | {r['pixels']} | {r['method']} | "
            f"{r['wall_s']:.2f} | {t['compile']:.2f} | {t['multistart']:.2f} | "
            f"{t['solve']:.3f} | {1e6 * t['solve'] / r['pixels']:.1f} | {r['steps']} | "
            f"{t['analysis']:.2f} | {r['error']:.1e} | {r['peak_rss_mib']:.0f} |")
    return "\n".join(lines)


def _bench_many(count: int, size: int) -> dict:
    """Throughput of `fit_many` on `count` random data_synth scenes (in this process's
    devices: the parent sets `--xla_force_host_platform_device_count`)."""
    folders = data_synth.write_random(count, Path(tempfile.mkdtemp()), seed=7, size=(size, size))
    scenes = [data_synth.neutral_scene(f / "scene.json") for f in folders]
    start = time.perf_counter()
    results, timing = fitting.fit_many(scenes)
    total = time.perf_counter() - start
    return {
        "devices": jax.device_count(), "scenes": count, "size": size,
        "compile_s": timing.compile_seconds, "solve_s": timing.seconds, "groups": timing.groups,
        "staging_s": timing.staging_seconds, "start_s": timing.start_seconds,
        "analysis_s": timing.analysis_seconds,
        "total_s": total, "scenes_per_s": count / timing.seconds,
        "scenes_per_s_total": count / total,
        "converged": sum(r.converged for r in results),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def run_many(*, count: int = 64, size: int = 64, repeats: int = 3) -> list[dict]:
    """`_bench_many` on one and two forced devices, `repeats` times in alternation (each in
    its own process); per device count, the median of each figure."""
    runs: dict[int, list[dict]] = {1: [], 2: []}
    for _ in range(repeats):
        for devices in runs:
            flags = f"--xla_force_host_platform_device_count={devices}"
            runs[devices].append(_child(["many", str(count), str(size)],
                                        f"bench many ({devices} devices)",
                                        env={"XLA_FLAGS": flags}))
    return [{key: float(np.median([r[key] for r in rows])) if isinstance(rows[0][key], float)
             else rows[0][key] for key in rows[0]} | {"repeats": repeats}
            for rows in runs.values()]


def render_many(rows: list[dict]) -> str:
    lines = ["| devices | scenes | size | buckets | staging s | multi-start s | compile s | "
             "solve s | analysis s | total s | scenes / s (solve) | scenes / s (total) | "
             "converged | peak RSS MiB |", "|---" * 14 + "|"]
    for r in rows:
        lines.append(
            f"| {r['devices']} | {r['scenes']} | {r['size']}² | {r['groups']} | "
            f"{r['staging_s']:.1f} | {r['start_s']:.1f} | {r['compile_s']:.1f} | "
            f"{r['solve_s']:.2f} | "
            f"{r['analysis_s']:.1f} | {r['total_s']:.1f} | {r['scenes_per_s']:.1f} | "
            f"{r['scenes_per_s_total']:.2f} | {r['converged']}/{r['scenes']} | "
            f"{r['peak_rss_mib']:.0f} |"
        )
    return "\n".join(lines)


def _textured_one(size: int, rates: tuple[float, ...]) -> dict:
    """The `textured` preset at `size` (colour texture `size` x `size`, four views of it):
    a fit from the neutral guess on exact float64 targets, twice in this process (the second
    is warm), its errors over the observed texels, and Adam on the texels at the fitted
    shininess (the usual way: a tuned learning rate, the best of `rates`), timed to 1e-4."""
    folder = data_synth.write_preset("textured", Path(tempfile.mkdtemp()) / "t", size=(size, size))
    with jax.enable_x64(True):
        truth = dl.load_scene(folder / "scene.json")
        exact = [np.asarray(t) for t in truth.render()]
    scene = data_synth.neutral_scene(folder / "scene.json")
    true = {"print": {f: np.asarray(truth.textures.get(0, f).texels) for f in
                      ("diffuse", "specular")}}
    start = time.perf_counter()
    cold = fitting.fit(scene, exact)
    cold_s = time.perf_counter() - start
    start = time.perf_counter()
    warm = fitting.fit(scene, exact)
    warm_s = time.perf_counter() - start
    errors = fitting.texture_errors(warm, true)
    row = {"size": size, "cold_s": cold_s, "warm_s": warm_s, "timings": warm.timings,
           "cold_timings": cold.timings, "steps": warm.iterations,
           "errors": errors, "converged": warm.converged,
           "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    row["adam"] = _textured_adam(scene, exact, warm, true, warm_s, rates)
    if size == 128:
        _texture_picture(warm, true, Path(__file__).parent / "texture_fit.png")
    return row


def _textured_adam(scene, exact, result, true, warm_seconds: float, rates) -> dict:
    """optax Adam on every free unknown (texels and constants) at the fitted shininess, the
    learning rate the best of `rates` and past them while the best is at an end (4000 steps
    each): seconds to every observed texel within 1e-4, the best rate run on to 25x the
    warm fit's `warm_seconds`."""
    import fitting._texels as tex
    from fitting._params import resolve_free

    free = fitting.DEFAULT_FREE
    with jax.enable_x64(True):
        problem = build_problem(scene, exact, free=tex.textured_free(scene, free))
        staged = tex.stage_textured(scene, problem, resolve_free(free, scene.material_names),
                                    scene.gbuffers())
        staged = eqx.tree_at(lambda p: p.shininess, staged, jnp.asarray(
            [result.materials["print"].shininess]))
        bases = tex.light_bases(staged, staged.shininess)
        blocks = {b.field: b for b in staged.blocks}
        target = {f: jnp.asarray(true["print"][f].reshape(-1, 3).T) for f in true["print"]}
        seen = {f: jnp.asarray(result.textures["print"][f].observed.reshape(-1)) for f in target}

        def loss(x):
            images = tex.apply(staged, bases, x)
            return 0.5 * sum(jnp.sum((a - v.target) ** 2) for v, a in zip(staged.views, images))

        def error(x):
            worst = 0.0
            for f, t in target.items():
                b = blocks[f]
                e = jnp.abs(x[:, b.offset:b.offset + b.size] - t) / jnp.maximum(jnp.abs(t), 1e-3)
                worst = jnp.maximum(worst, jnp.max(jnp.where(seen[f][None, :], e, 0.0)))
            return worst

        def sweep(rate):
            optimizer = optax.adam(rate)

            @jax.jit
            def run(x, state, optimizer=optimizer):
                def step(carry, _):
                    x, state = carry
                    g = jax.grad(loss)(x) * staged.free_mask
                    updates, state = optimizer.update(g, state)
                    x = optax.apply_updates(x, updates)
                    return (x, state), error(x)
                (x, state), errs = jax.lax.scan(step, (x, state), None, length=500)
                return x, state, errs

            x = staged.start
            state = optimizer.init(x)
            run(x, state)  # compile
            entry = {"rate": rate, "run": run, "x": x, "state": state, "errs": [],
                     "ran_s": 0.0, "steps": None}
            _adam_chunks(entry, lambda e: len(e["errs"]) < 4000)
            return entry

        # Sooner to 1e-4, else nearer it (a diverged run last).
        key = lambda e: (e["steps"] or math.inf,
                         e["errs"][-1] if math.isfinite(e["errs"][-1]) else math.inf)
        runs = [sweep(rate) for rate in rates]
        # A tuned rate beats both its neighbours: while the best is at an end of the sweep,
        # the sweep goes on past it (3x a step, 4 more at most).
        for _ in range(4):
            best = min(runs, key=key)
            ordered = sorted(runs, key=lambda e: e["rate"])
            if best is ordered[-1]:
                runs.append(sweep(best["rate"] * 3))
            elif best is ordered[0]:
                runs.append(sweep(best["rate"] / 3))
            else:
                break
        best = min(runs, key=key)
        # The best rate, on until it reaches 1e-4 or has run 25x the warm fit's time: past
        # that the fit is at least 25x sooner, whatever Adam does later.
        _adam_chunks(best, lambda e: e["ran_s"] < 25.0 * warm_seconds)
    per_step = best["ran_s"] / len(best["errs"])
    return {"rate": best["rate"], "steps": best["steps"], "final_error": best["errs"][-1],
            "seconds": None if best["steps"] is None else best["steps"] * per_step,
            "ran_s": best["ran_s"], "ran_steps": len(best["errs"]),
            "limit_s": 25.0 * warm_seconds}


def _adam_chunks(entry: dict, go_on) -> None:
    """Adam's run of `entry` on, 500 steps at a time, while `go_on(entry)` and 1e-4 is not
    reached: the first step reaching it in `entry["steps"]`."""
    while entry["steps"] is None and go_on(entry):
        start = time.perf_counter()
        entry["x"], entry["state"], errs = jax.block_until_ready(
            entry["run"](entry["x"], entry["state"]))
        entry["ran_s"] += time.perf_counter() - start
        hit = np.flatnonzero(np.asarray(errs) < 1e-4)
        if hit.size:
            entry["steps"] = len(entry["errs"]) + int(hit[0]) + 1
        entry["errs"].extend(np.asarray(errs).tolist())


def _texture_picture(result, true, path: Path) -> None:
    """target | fit | log10 relative error of the colour texture (unobserved texels gray)."""
    from matplotlib.figure import Figure

    fitted = np.asarray(result.textures["print"]["diffuse"].texture.texels)
    truth = true["print"]["diffuse"]
    seen = result.textures["print"]["diffuse"].observed
    error = np.where(seen, np.log10(np.max(np.abs(fitted - truth) / np.maximum(truth, 1e-3),
                                           axis=-1) + 1e-17), np.nan)
    fig = Figure(figsize=(11, 3.6), layout="constrained")
    axes = fig.subplots(1, 3)
    shown = lambda t: np.asarray(dl.srgb_encode(np.clip(t, 0.0, 1.0)))
    axes[0].imshow(shown(truth), interpolation="nearest")
    axes[0].set_title("true colour texture")
    axes[1].imshow(shown(fitted), interpolation="nearest")
    axes[1].set_title("fitted (from flat gray)")
    image = axes[2].imshow(error, cmap="magma", interpolation="nearest")
    axes[2].set_title("log10 relative error per texel")
    fig.colorbar(image, ax=axes[2], shrink=0.9)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.savefig(path, dpi=80)


def run_textured(sizes=(64, 128, 256)) -> list[dict]:
    rows = []
    for size in sizes:
        # Adam's rates: a sweep at the smaller sizes, then the best so far and its neighbours.
        best = [r["adam"]["rate"] for r in rows if r.get("adam")]
        rates = TEXEL_ADAM_RATES if not best else [best[-1] / 3, best[-1], best[-1] * 3]
        rows.append(_child(["textured-one", str(size), ",".join(map(str, rates))],
                           f"textured {size}", env={"DIFFLIGHT_CACHE": "off"}, timeout=3600))
        print(render_textured(rows[-1:]).splitlines()[-1], flush=True)
    return rows


def render_textured(rows: list[dict]) -> str:
    lines = ["| size (views, colour texture) | unknowns | cold fit s | warm fit s | staging s | "
             "solve s | analysis s | LM steps | max rel. error colour / specular | "
             "Adam to 1e-4 s (rate) | peak RSS MiB |", "|---" * 11 + "|"]
    for r in rows:
        t = r["timings"]
        e = r["errors"]
        adam = r.get("adam")
        if adam is None:
            adam_text = "not run"
        elif adam["seconds"] is None:
            adam_text = (f"not reached in {adam['ran_steps']} steps ({adam['ran_s']:.0f} s "
                         f"= {adam['ran_s'] / r['warm_s']:.0f}× the warm fit, error "
                         f"{adam['final_error']:.1e}; rate {adam['rate']:g})")
        else:
            # The texels are there after the solve; the analysis adds their standard errors.
            texels = t.get("staging", 0) + t["solve"]
            adam_text = (f"{adam['seconds']:.1f} = {adam['seconds'] / r['warm_s']:.1f}× the "
                         f"warm fit, {adam['seconds'] / texels:.1f}× its texels "
                         f"({adam['rate']:g})")
        unknowns = 3 * (r["size"] ** 2 + (r["size"] // 8) ** 2 + 1)
        lines.append(
            f"| {r['size']}² | {unknowns} | {r['cold_s']:.1f} | {r['warm_s']:.1f} | "
            f"{t.get('staging', 0):.1f} | {t['solve']:.1f} | {t['analysis']:.1f} | {r['steps']} | "
            f"{e['print.diffuse']['max']:.1e} / {e['print.specular']['max']:.1e} | {adam_text} | "
            f"{r['peak_rss_mib']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a reduced set, under a minute")
    parser.add_argument("--out", default="bench_out", help="output folder (default: bench_out)")
    parser.add_argument("--runs", type=int, default=5, help="timed runs per solver (median)")
    args = parser.parse_args(argv)
    run_bench(quick=args.quick, out=Path(args.out), runs=args.runs)
    print(f"wrote {Path(args.out) / 'bench.md'}, bench.json and error_vs_time.png")
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["many"]:
        print(json.dumps(_bench_many(int(sys.argv[2]), int(sys.argv[3]))))
    elif sys.argv[1:2] == ["ttr-first-fit"]:
        print(json.dumps(_ttr_first_fit(Path(sys.argv[2]))))
    elif sys.argv[1:2] == ["ttr-inprocess"]:
        print(json.dumps(_ttr_inprocess(Path(sys.argv[2]))))
    elif sys.argv[1:2] == ["materials"]:
        count, size, method = int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
        print(json.dumps(_many_materials_one(count, size, method)))
    elif sys.argv[1:2] == ["textured-one"]:
        rates = tuple(float(rate) for rate in sys.argv[3].split(","))
        print(json.dumps(_textured_one(int(sys.argv[2]), rates)))
    elif sys.argv[1:2] == ["textures"]:  # this section alone
        print(render_textured(run_textured()))
    elif sys.argv[1:2] == ["textured-process"]:  # this section alone
        print(render_time_to_result(run_textured_process(), 256, "textured preset"))
    elif sys.argv[1:2] == ["many-materials"]:  # this section alone
        print(render_many_materials(run_many_materials()))
    elif sys.argv[1:2] == ["ttr"]:  # this section alone: `python benchmarks/bench.py ttr`
        print(render_time_to_result(run_time_to_result(), 256))
    elif sys.argv[1:2] == ["child"]:
        preset, size, runs, solvers = sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
        print(json.dumps(_bench_one(preset, size, runs, solvers.split(","))))
    else:
        sys.exit(main())
