"""Test collection: the core without torch (Python 3.9 with the devkit's pins) still tests itself.

CI installs torch but not the nuPlan devkit (it is not on PyPI): there the adapter tests (marker
``nuplan``) skip, and they run in the devkit's venv (``python -m pytest -m nuplan``, docs/nuplan.md).
Where torch is absent, the test files that need it are left out of collection and the session
header says so.
"""

import importlib.util

TORCH_TEST_FILES = [
    "test_cache.py",
    "test_checkpoint.py",
    "test_features.py",
    "test_losses.py",
    "test_model.py",
    "test_overlays.py",
    "test_evaluate_cli.py",
    "test_topology.py",
    "test_trainer.py",
    "test_training_metrics.py",
    "test_mechanisms.py",
    "test_closed_loop_val.py",
]

HAS_TORCH = importlib.util.find_spec("torch") is not None
collect_ignore = [] if HAS_TORCH else list(TORCH_TEST_FILES)
if HAS_TORCH:
    import torch

    # Test models are tiny: one intra-op thread is as fast, and on a busy machine (a training run
    # beside the tests) OpenMP's spinning threads otherwise slow them down by an order of magnitude.
    torch.set_num_threads(1)


def pytest_report_header(config):
    """:return: a header line naming what was left out, when anything was."""
    if HAS_TORCH:
        return None
    return f"torch is not installed: left out {', '.join(TORCH_TEST_FILES)}"


def pytest_addoption(parser):
    """``--fuzz-seeds N``: how many seeds the bounded fuzz of ``tests/test_planner_guard.py`` runs
    (default: ``BETOP_FUZZ_SEEDS``, else CI's budget of one seed)."""
    parser.addoption("--fuzz-seeds", action="store", default=None, help="seeds of the planner fuzz (env BETOP_FUZZ_SEEDS; default 1)")
