"""One process of `test_batch.py::test_two_processes_match_one_process`: joins a
`jax.distributed` group of two CPU processes (one device each, Gloo collectives), runs
`fit_many` on the test scenes over both processes' devices, and prints its results as JSON."""

import json
import sys

import jax


def main(process_id: int, port: int):
    jax.config.update("jax_num_cpu_devices", 1)
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(f"localhost:{port}", num_processes=2, process_id=process_id)
    assert jax.device_count() == 2 and jax.local_device_count() == 1

    from test_batch import _cases

    import fitting

    scenes, targets, _ = _cases()
    results, _ = fitting.fit_many(scenes, targets)
    print(json.dumps([{"materials": r.to_dict()["materials"], "std_errors": r.std_errors,
                       "iterations": r.iterations, "converged": r.converged}
                      for r in results]))


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]))
