"""One process of the two-process tests in `test_batch.py`: joins a `jax.distributed` group
of two CPU processes (one device each, Gloo collectives), fits over both processes' devices,
and prints its results as JSON.

`many`: `fit_many` on the batch test scenes. `fit`: one `fit(..., devices=jax.devices())`,
its pixels split between the processes."""

import json
import sys

import jax


def _summary(result) -> dict:
    return {"materials": result.to_dict()["materials"], "std_errors": result.std_errors,
            "iterations": result.iterations, "converged": result.converged}


def main(mode: str, process_id: int, port: int):
    jax.config.update("jax_num_cpu_devices", 1)
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(f"localhost:{port}", num_processes=2, process_id=process_id)
    assert jax.device_count() == 2 and jax.local_device_count() == 1

    from test_batch import _cases, _sharded_fit_case

    import fitting

    if mode == "many":
        scenes, targets, _ = _cases()
        results, _ = fitting.fit_many(scenes, targets)
    else:
        scene, targets, free = _sharded_fit_case()
        results = [fitting.fit(scene, targets, free=free, devices=jax.devices())]
    print(json.dumps([_summary(r) for r in results]))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
