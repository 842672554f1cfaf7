"""Test setup: CPU backend and XLA flag before jax starts, one compilation cache per run, timings.

What lives here, all in the process that runs pytest (the xdist controller) and in each
worker it starts:

- **CPU backend and the CPU XLA flag**, set before jax is imported anywhere.
- **One persistent XLA compilation cache per run**, shared by the xdist workers (and by the
  subprocesses tests start): a test that builds the same jitted function in a fresh closure, or a
  second file that compiles the same step, loads the executable instead of compiling it again. The
  controller creates a fresh directory in `pytest_configure` and removes it at the end, so every
  run (CI included) starts cold and what is measured is a clean clone's time. Set
  ``CLOAK_TEST_XLA_CACHE=/some/dir`` to keep a cache across runs (local work; not removed), or
  ``CLOAK_TEST_XLA_CACHE=off`` for none.
- **Compile share per test**: every jax trace, lowering and backend compile (persistent-cache loads
  included) is timed through `jax.monitoring` and charged to the test phase it ran in (a module
  fixture's build goes to the first test that uses it, as with ``--durations``). With
  ``--durations=N`` the end of the run lists the N slowest tests with their compile seconds; with
  ``CLOAK_TEST_TIMES=path.json`` every test's times are written there. CPU seconds (the process's
  threads plus its finished subprocesses) are listed too: on a shared machine they say more about
  a test's cost than its wall time. A test that runs jax in a
  subprocess adds that process's compile seconds with ``record_property("subprocess_compile_s", s)``.
- **Heaviest files first** (`HEAVY_FILES`), for the balance of the two xdist workers.
- **A whole-run time budget** (off by default): ``CLOAK_TEST_BUDGET_S=1200`` makes the run fail,
  with a banner naming the budget and the slowest tests, when it takes longer than 1200 s.
"""

import json
import os
import resource
import shutil
import tempfile
import time

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

# XLA's CPU backend at -O0 for the tests (LLVM code generation is most of what the suite spends;
# see docs/test_times.md, "The suite at -O0"). The level is LLVM's: it changes how fast the compiled
# code runs, not the operations it computes (XLA CPU keeps fast-math off at every level), and no
# test's tolerance changed for it. Subprocesses that tests start inherit it through XLA_FLAGS.
# CLOAK_TEST_XLA_OPT=default runs the suite at XLA's own level (what users run), 1-3 at that level.
OPT_ENV = "CLOAK_TEST_XLA_OPT"
_opt = os.environ.get(OPT_ENV, "0")
if _opt not in ("0", "1", "2", "3", "default"):
    raise RuntimeError(f"{OPT_ENV}={_opt!r}: expected 0, 1, 2, 3 or default")
if _opt != "default" and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_backend_optimization_level={_opt}").strip()

import cloak_jax  # noqa: E402,F401  (sets XLA_FLAGS before jax starts)

CACHE_ENV = "CLOAK_TEST_XLA_CACHE"
BUDGET_ENV = "CLOAK_TEST_BUDGET_S"
TIMES_ENV = "CLOAK_TEST_TIMES"
# Compiles shorter than this are not written to disk (serializing them costs about what they save).
CACHE_MIN_COMPILE_S = 0.5
COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)

# Heaviest files first (measured: docs/test_times.md), so the two xdist workers finish together
# (longest first is near-optimal for two workers). xdist hands out whole files in collection order
# only with `--dist loadfile --no-loadscope-reorder`; by default it starts with the files that
# have the MOST tests, which puts these few-test heavy files last. Other files keep their order.
# Order: each file's wall seconds summed over its tests in the quiet -O0 run of session 13
# (docs/test_times.md, "The suite at -O0"), less what the speed3 round then cut from its tests
# (measured per test, alone: test_calibration -54 s, test_raster -30, test_ik -30, test_kinematics
# -16, test_retarget -22, train/test_masks -17, model/test_learns -42), largest first; the rest are
# under 15 s each. Handed out longest first, that run's files split 904 / 904 s over two workers;
# its actual order (the six files of session 12's list first) gave 964 / 844 s.
HEAVY_FILES = (
    "tests/test_policy.py",  # 220 s
    "tests/test_calibration.py",  # ~184 s
    "tests/test_raster.py",  # ~171 s
    "tests/train/test_masks.py",  # ~142 s
    "tests/test_retarget.py",  # ~125 s
    "tests/train/test_sharding.py",  # 97 s
    "tests/test_kinematics.py",  # ~92 s
    "tests/test_ik.py",  # ~88 s
    "tests/sim/test_oracle.py",  # 82 s
    "tests/train/test_resume.py",  # 73 s
    "tests/model/test_learns.py",  # ~65 s
    "tests/model/test_masking.py",  # 22 s
    "tests/train/test_config.py",  # 18 s
    "tests/serving/test_real_policy.py",  # 18 s
    "tests/test_lie.py",  # 17 s
    "tests/test_augment.py",  # 17 s
)

_compile_s = [0.0]  # this process's running total of compile seconds
_state: dict = {"start": time.monotonic(), "own_cache": None, "tests": {}}


def _is_worker(config) -> bool:
    return hasattr(config, "workerinput")


def _use_cache(path: str) -> None:
    """Point this process's jax (and, through the environment, its subprocesses') at `path`."""
    import jax

    os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(CACHE_MIN_COMPILE_S)
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _on_duration(event: str, seconds: float, **_) -> None:
    if event in COMPILE_EVENTS:
        _compile_s[0] += seconds


def pytest_configure(config):
    import jax

    if not _is_worker(config):
        _state["start"] = time.monotonic()
        budget = os.environ.get(BUDGET_ENV)
        if budget:  # checked now, not after a long run
            try:
                _state["budget_s"] = float(budget)
            except ValueError:
                raise pytest.UsageError(f"{BUDGET_ENV}={budget!r}: expected seconds, e.g. {BUDGET_ENV}=1200") from None
        if CACHE_ENV not in os.environ:  # a fresh cache for this run; workers inherit the variable
            _state["own_cache"] = tempfile.mkdtemp(prefix="cloak-xla-cache-")
            os.environ[CACHE_ENV] = _state["own_cache"]
    path = os.environ[CACHE_ENV]
    if path.lower() != "off":
        _use_cache(path)
    jax.monitoring.register_event_duration_secs_listener(_on_duration)


def pytest_collection_modifyitems(config, items):
    rank = {f: i for i, f in enumerate(HEAVY_FILES)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))  # stable: files stay whole


def pytest_unconfigure(config):
    if _state["own_cache"] is not None:
        shutil.rmtree(_state["own_cache"], ignore_errors=True)
        os.environ.pop(CACHE_ENV, None)
        _state["own_cache"] = None


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Attach the compile seconds spent in this phase (setup / call / teardown) to its report."""
    outcome = yield
    report = outcome.get_result()
    start = item.stash.get(_PHASE_START, {}).get(call.when)
    if start is not None:
        report.user_properties.append((f"compile_s_{call.when}", _compile_s[0] - start[0]))
        report.user_properties.append((f"cpu_s_{call.when}", _cpu_s() - start[1]))


_PHASE_START = pytest.StashKey[dict]()


def _cpu_s() -> float:
    """CPU seconds of this process (all threads) and of its finished subprocesses."""
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + kids.ru_utime + kids.ru_stime


def _mark_phase(item, when):
    item.stash.setdefault(_PHASE_START, {})[when] = (_compile_s[0], _cpu_s())


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    _mark_phase(item, "setup")


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_call(item):
    _mark_phase(item, "call")


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_teardown(item):
    _mark_phase(item, "teardown")


def pytest_runtest_logreport(report):
    """Controller side (or the only process): sum each test's phases, wall and compile seconds."""
    t = _state["tests"].setdefault(report.nodeid, {"wall_s": 0.0, "cpu_s": 0.0, "compile_s": 0.0, "worker": None})
    t["wall_s"] += report.duration
    props = dict(report.user_properties)
    t["compile_s"] += props.get(f"compile_s_{report.when}", 0.0)
    t["cpu_s"] += props.get(f"cpu_s_{report.when}", 0.0)
    if report.when == "call":  # what a test's subprocess compiled, where the test reports it
        t["compile_s"] += props.get("subprocess_compile_s", 0.0)
    node = getattr(report, "node", None)  # xdist: the worker that ran it
    t["worker"] = getattr(getattr(node, "gateway", None), "id", None)


def _slowest(n):
    rows = sorted(_state["tests"].items(), key=lambda kv: -kv[1]["wall_s"])
    return rows if n is None else rows[:n]


@pytest.hookimpl(tryfirst=True)
def pytest_sessionfinish(session, exitstatus):
    if _is_worker(session.config):
        return
    elapsed = time.monotonic() - _state["start"]
    _state["elapsed"] = elapsed
    path = os.environ.get(TIMES_ENV)
    if path:
        with open(path, "w") as f:
            json.dump({"elapsed_s": elapsed, "tests": dict(_slowest(None))}, f, indent=1)
    budget_s = _state.get("budget_s")
    if budget_s is not None:
        if elapsed > budget_s:
            _state["over_budget"] = (elapsed, budget_s)
            if session.exitstatus == pytest.ExitCode.OK:
                session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    n = config.getoption("durations", None)
    if n is not None and _state["tests"]:
        tr = terminalreporter
        tr.write_sep("=", f"compile share of the {'' if n == 0 else str(n) + ' '}slowest tests (setup+call+teardown)")
        for nodeid, t in _slowest(n or None):
            share = t["compile_s"] / t["wall_s"] if t["wall_s"] > 0 else 0.0
            tr.write_line(f"{t['wall_s']:8.1f}s  cpu {t['cpu_s']:7.1f}s  compile {t['compile_s']:7.1f}s ({share:4.0%})"
                          f"  {nodeid}")
        tr.write_line("(fixture builds go to their first test; a subprocess's compiles count where the test reports"
                      " them with record_property('subprocess_compile_s', s))")
    over = _state.get("over_budget")
    if over:
        elapsed, budget_s = over
        terminalreporter.write_sep("!", f"TEST TIME BUDGET EXCEEDED: {elapsed:.0f} s > {budget_s:.0f} s", red=True)
        terminalreporter.write_line(f"The whole run must finish within {BUDGET_ENV}={budget_s:.0f} s. Slowest tests:")
        for nodeid, t in _slowest(10):
            terminalreporter.write_line(f"  {t['wall_s']:8.1f}s  {nodeid}")
        terminalreporter.write_line("Make them cheaper (see docs/test_times.md) or raise the budget deliberately.")

