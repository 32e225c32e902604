import os
import uuid

import pytest
import torch
from sqlalchemy import create_engine
from sqlalchemy.exc import OperationalError

from slurm_cluster import slurm_cluster  # noqa: F401  (tests/test_slurm.py's session fixture)

PG_URL = os.environ.get("AECTL_TEST_PG", "postgresql+psycopg://postgres@127.0.0.1:5432/test")

# One thread per process, as the workers run: faster on a small machine and bitwise reproducible.
torch.set_num_threads(1)
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(autouse=True)
def private_cost_cache(tmp_path_factory, monkeypatch):
    """Cost estimates measured by tests stay out of the user's cache (subprocesses inherit this)."""
    monkeypatch.setenv("AECTL_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "aectl-cache"))


@pytest.fixture
def sqlite_url(tmp_path):
    return f"sqlite:///{tmp_path / 'aectl.db'}"


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def url(request, tmp_path):
    """A fresh database URL, once on SQLite and once on the test PostgreSQL server."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'queue.db'}"
    return request.getfixturevalue("pg_url")


@pytest.fixture
def pg_url():
    """A URL of the test PostgreSQL server whose search path is a schema of its own, dropped after."""
    schema = f"aectl_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(PG_URL)
    try:
        with admin.begin() as conn:
            conn.exec_driver_sql(f"CREATE SCHEMA {schema}")
    except OperationalError as error:
        pytest.skip(f"PostgreSQL not reachable at {PG_URL}: {str(error).splitlines()[0]}")
    yield f"{PG_URL}?options=-csearch_path%3D{schema}"
    with admin.begin() as conn:
        conn.exec_driver_sql(f"DROP SCHEMA {schema} CASCADE")
    admin.dispose()


@pytest.fixture(scope="module")
def cli():
    """``cli(*args)``: aectl run in this process by Typer's CliRunner (modules that need another
    runner define their own ``cli``)."""
    from typer.testing import CliRunner

    from aectl.cli import _register_commands, app

    if not any(getattr(g, "name", None) == "report" for g in app.registered_groups):
        _register_commands()
    runner = CliRunner()
    return lambda *args: runner.invoke(app, list(args))


@pytest.fixture
def fake_runs(monkeypatch):
    """``fake_runs(fn)``: the worker's runs become ``fn(config, seed, **options)``, one call per job
    (the worker hands a job and its evaluation variants to aectl.runner.run_together at once). A
    fake has no stacked form, so the worker claims one run at a time, whatever the group width."""
    import aectl.runner
    import aectl.worker

    def install(fn):
        monkeypatch.setattr(aectl.runner, "run_together",
                            lambda configs, seed, **options: [fn(config, seed, **options)
                                                              for config in configs])
        monkeypatch.setattr(aectl.worker, "claim_group", lambda engine, first, *args, **kwargs: [first])
    return install
