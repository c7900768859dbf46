import os

import jax
import pytest


# Tests compile afresh: the persistent compilation cache that fits turn on by default is off
# here (tests/test_render_cli.py turns it on in a child process to test it).
os.environ["DIFFLIGHT_CACHE"] = "off"


# Two CPU devices for the sharding tests; this must run before any JAX operation.
jax.config.update("jax_num_cpu_devices", 2)
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")


# A test worker compiles thousands of programs, and each compiled kernel keeps memory
# mappings of its own: past the kernel's `vm.max_map_count` the next compilation aborts
# the process (two CI runs lost a worker so; one held 63,987 mappings at the end of a
# passing run). A fit drops the compiled programs past `MAX_MAPPINGS`; a test file can
# compile more than the margin that leaves, so workers check between tests, at 30,000.
@pytest.fixture(autouse=True)
def _bounded_mappings():
    yield
    from fitting._cache import bound_compiled_code  # after the device set-up above

    bound_compiled_code(30_000)


@pytest.fixture
def float32():
    """Run a test body with x64 off (arrays made inside are float32)."""
    with jax.enable_x64(False):
        yield


@pytest.fixture
def report_line(request):
    """`report_line(text)` shows `text` in the run's summary (property case counts, statistics).

    Lines travel as the test report's `user_properties`, so they survive pytest-xdist workers,
    whose own stdout is not shown.
    """
    return lambda text: request.node.user_properties.append(("report", text))


def pytest_terminal_summary(terminalreporter):
    lines = [
        value
        for reports in terminalreporter.stats.values()
        for report in reports
        if getattr(report, "when", None) == "call"
        for key, value in getattr(report, "user_properties", ())
        if key == "report"
    ]
    if lines:
        terminalreporter.section("case counts and statistics")
        for line in sorted(lines):
            terminalreporter.write_line(line)
