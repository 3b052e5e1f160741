import numpy as np
import pytest
from hypothesis import settings

# Deterministic property tests (scipy's conftest pattern).
settings.register_profile("lisc", derandomize=True, database=None, deadline=None,
                          max_examples=40)
settings.load_profile("lisc")


@pytest.fixture(scope="session", autouse=True)
def _one_blas_thread():
    """Tiny-matrix numerics run on one BLAS thread (as the CLI's design does): a second
    thread only adds synchronisation, and beside the other test worker on a 2-core machine
    it made the hard-game Nash set 3 × slower (56 s → 168 s). A test about threads sets its
    own limit inside this one."""
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=1, user_api="blas"):
        yield


#: The fast layer's slowest modules, slowest first (their summed test time on the 2-core VM,
#: 2026-12-22; docs/benchmarks.md). The Makefile runs the fast layer on one worker more
#: than the cores with whole modules as the unit (``--dist loadscope
#: --no-loadscope-reorder``): handed out longest first, the workers end together (xdist's
#: own order, by the number of tests, left one worker running a long module alone at the
#: end).
SLOWEST_FIRST = (
    "tests/test_cli.py", "tests/study/test_lisc_share.py", "tests/controllers/test_nash.py",
    "tests/controllers/test_lisc_task.py", "tests/app/test_postgres_study.py",
    "tests/study/test_end_to_end.py", "tests/app/test_session_bot.py", "tests/app/test_join.py",
    "tests/app/test_live_run.py", "tests/study/test_cohort.py", "tests/app/test_routes.py",
    "tests/study/test_statistics.py", "tests/app/test_cluster.py",
    "tests/controllers/test_design.py", "tests/study/test_store_contract.py",
    "tests/study/test_virtual_subject.py",
    # the e2e pass on two workers (slowest first, 2026-12-22)
    "tests/app/test_pages.py", "tests/app/test_workers.py", "tests/app/test_web.py",
    "tests/app/test_join_browser.py", "tests/app/test_faults.py",
    "tests/app/test_postgres_server.py", "tests/app/test_integrity.py",
    "tests/app/test_serve_errors.py", "tests/app/test_security.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {m: i for i, m in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))


@pytest.fixture
def rng():
    return np.random.default_rng(20261214)


@pytest.fixture(scope="session")
def paper_design():
    """The full design pipeline at the paper set (computed once per session)."""
    from controllers import run_design
    return run_design()


def _work_tree_status():
    """``git status --porcelain`` of the checkout, or None outside one."""
    import subprocess
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    try:
        r = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=root,
                           capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return set(r.stdout.splitlines()) if r.returncode == 0 else None


@pytest.fixture(scope="session", autouse=True)
def _leaves_the_work_tree_as_it_was():
    """A test that writes into the work tree (a database named ``-q`` once went into the
    repository this way) fails the session: tests write under ``tmp_path`` only."""
    before = _work_tree_status()
    yield
    after = _work_tree_status()
    if before is not None and after is not None and after - before:
        pytest.fail(f"the tests left files in the work tree: {sorted(after - before)}")


@pytest.fixture(scope="session")
def pg_cluster():
    """One throwaway PostgreSQL cluster per test process (:mod:`tests.pgcluster`)."""
    from tests.pgcluster import PgCluster
    cluster = PgCluster().start()
    yield cluster
    cluster.stop()


@pytest.fixture
def pg_url(pg_cluster):
    """The URL of a new, empty PostgreSQL database."""
    return pg_cluster.new_database()


@pytest.fixture(params=["sqlite", "postgresql"])
def any_db(request, tmp_path):
    """A new database of each kind: an SQLite path, then a PostgreSQL URL (the store's
    contract holds on both)."""
    if request.param == "sqlite":
        return str(tmp_path / "contract.db")
    return request.getfixturevalue("pg_url")
