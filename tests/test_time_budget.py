"""The whole-run time budget (`CLOAK_TEST_BUDGET_S`, tests/conftest.py) fails a run loudly, and only past it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHEAP = "tests/sim/test_paper.py"  # a file without jax compiles: the run takes a few seconds


def _pytest(budget: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "CLOAK_TEST_BUDGET_S": budget}
    env.pop("PYTEST_XDIST_WORKER", None)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider", CHEAP],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


def test_a_run_over_budget_fails_with_a_banner_and_one_within_passes():
    over = _pytest("0.01")
    assert over.returncode == 1, over.stdout[-2000:]
    assert "TEST TIME BUDGET EXCEEDED" in over.stdout and "CLOAK_TEST_BUDGET_S=0 s" in over.stdout
    assert "passed" in over.stdout  # the tests themselves passed: only the budget failed the run
    within = _pytest("3600")
    assert within.returncode == 0 and "BUDGET" not in within.stdout, within.stdout[-2000:]


def test_a_malformed_budget_is_a_usage_error_at_start():
    bad = _pytest("20min")
    assert bad.returncode == 4, bad.stdout[-2000:] + bad.stderr[-2000:]
    assert "CLOAK_TEST_BUDGET_S='20min': expected seconds" in bad.stdout + bad.stderr
