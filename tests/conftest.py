"""Shared fixtures for process tests (real processes over localhost Zenoh).

* ``run_id``: a unique namespace per test (``"t" + 12 hex digits``).
* ``zenoh_router``: an :class:`EmbeddedRouter` on a free 127.0.0.1 port, per test.
* ``zenoh_session``: an in-test client session connected to ``zenoh_router``.
* ``supervisor``: a :class:`Supervisor` whose run directory is under ``tmp_path``;
  shut down at teardown. When the test fails, the last lines of every child's log are
  attached to the failure report (``pytest_runtest_makereport`` below).
* ``spawn_python``: ``spawn_python(name, script_or_code, *args)`` starts
  ``sys.executable <script> *args`` (or ``-c <code>``) under ``supervisor`` with
  ``RDLMPC_ZENOH_CONNECT`` (router endpoint) and ``RDLMPC_RUN_ID`` in its environment.
"""

from __future__ import annotations

import os
import sys
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from rdlmpc.launch.supervisor import ProcessSpec, Supervisor
from rdlmpc.protocol.zenohcfg import EmbeddedRouter, client_config

TESTS_DIR = Path(__file__).resolve().parent
LOG_TAIL_LINES = 80


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]):
    outcome = yield
    rep = outcome.get_result()
    if not rep.failed:
        return
    for sup in getattr(item, "_rdlmpc_supervisors", ()):
        for name in sup:
            text = sup.tail(name, LOG_TAIL_LINES) or "(empty log)\n"
            rep.sections.append((f"child {name} log ({rep.when}, last lines)", text))


def pytest_configure(config: pytest.Config) -> None:
    """The test files go to the two xdist workers in :func:`pytest_collection_modifyitems`'s order, not
    reordered by xdist by their number of tests (its default puts the files of few long tests, the
    network ones, last, where one of them can keep a worker busy after the other has finished)."""
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist >= 3.8 (older ones: their reorder)
        config.option.loadscopereorder = False


def _weight(item: pytest.Item) -> int:
    """0 for a test that starts processes, 1 for a slow closed loop, 2 for the rest."""
    return 0 if item.get_closest_marker("network") else 1 if item.get_closest_marker("slow") else 2


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under xdist (one file per worker at a time), the files with network tests first, then those with
    slow ones, each group by number of tests, the many small files last: the longest files are
    started early and the short ones fill the end, so both workers finish at about the same time.
    The tests of a file keep their order (a stable sort by their file's key)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    by_file: dict[str, list[pytest.Item]] = {}
    for item in items:
        by_file.setdefault(item.nodeid.split("::", 1)[0], []).append(item)
    key = {f: (min(_weight(i) for i in its), -len(its)) for f, its in by_file.items()}
    items.sort(key=lambda item: key[item.nodeid.split("::", 1)[0]])


@pytest.fixture(scope="session", autouse=True)
def problem_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Compiled problems go to a directory of this test session, not the user's cache
    (children inherit ``RDLMPC_CACHE``), and the in-process reference loop uses the same directory:
    each problem structure is compiled once per session, by whichever test meets it first
    (compiling, not solving, is most of a short run's CPU).

    A controller or a preflight built in-process without a cache (``cache=None``: a private
    :class:`~rdlmpc.agents.compiled.ProblemCache`, compiled again by every test) takes this session's
    cache too. Problems are content-addressed (builder and compiler source, structure, settings,
    versions: :func:`~rdlmpc.agents.compiled.problem_key`), so a shared one is the one a private cache
    would compile; the tests of caching itself (tests/test_compiled.py, test_edges.py) pass their own."""
    from rdlmpc.agents import parametric, reference
    from rdlmpc.launch import admission
    from rdlmpc.protocol.cachedir import CACHE_ENV
    from rdlmpc.protocol.problemcache import DiskProblemCache

    if os.environ.get("PYTEST_XDIST_WORKER"):  # one directory for every worker of this run (writes are atomic)
        path = tmp_path_factory.getbasetemp().parent / "problems"
        path.mkdir(exist_ok=True)
    else:
        path = tmp_path_factory.mktemp("problems")
    old = os.environ.get(CACHE_ENV)
    os.environ[CACHE_ENV] = str(path)
    disk = DiskProblemCache(path)
    shared, reference.SHARED_PROBLEMS = reference.SHARED_PROBLEMS, disk
    private = parametric.ProblemCache, admission.ProblemCache  # the class each calls for a private cache
    parametric.ProblemCache = admission.ProblemCache = lambda: disk
    yield path
    reference.SHARED_PROBLEMS = shared
    parametric.ProblemCache, admission.ProblemCache = private
    if old is None:
        os.environ.pop(CACHE_ENV, None)
    else:
        os.environ[CACHE_ENV] = old


@pytest.fixture
def run_id() -> str:
    return "t" + uuid.uuid4().hex[:12]


@pytest.fixture
def zenoh_router() -> Iterator[EmbeddedRouter]:
    with EmbeddedRouter() as router:
        yield router


@pytest.fixture
def zenoh_session(zenoh_router: EmbeddedRouter) -> Iterator[zenoh.Session]:
    with zenoh.open(client_config([zenoh_router.endpoint])) as session:
        yield session


def _supervisor(request: pytest.FixtureRequest, run_dir: Path) -> Iterator[Supervisor]:
    sup = Supervisor(run_dir=run_dir)
    request.node.__dict__.setdefault("_rdlmpc_supervisors", []).append(sup)
    try:
        yield sup
    finally:
        sup.shutdown(grace_int=1.0, grace_term=1.0)


@pytest.fixture
def supervisor(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Supervisor]:
    yield from _supervisor(request, tmp_path / "run")


@pytest.fixture
def make_supervisor(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Callable[[str], Supervisor]]:
    """Extra supervisors (``make_supervisor("b")``), each with its own run dir."""
    gens: list[Iterator[Supervisor]] = []

    def make(label: str) -> Supervisor:
        gen = _supervisor(request, tmp_path / f"run-{label}")
        gens.append(gen)
        return next(gen)

    yield make
    for gen in reversed(gens):
        next(gen, None)


@pytest.fixture
def spawn_python(request: pytest.FixtureRequest, supervisor: Supervisor, run_id: str) -> Callable[..., int]:
    def spawn(
        name: str,
        script_or_code: str | Path,
        *args: str,
        env: dict[str, str | None] | None = None,
        required: bool = True,
        restart: bool = False,
        max_restarts: int = 3,
    ) -> int:
        path = Path(script_or_code)
        if isinstance(script_or_code, Path) or (str(script_or_code).endswith(".py") and path.exists()):
            argv = [sys.executable, str(path), *args]
        else:
            argv = [sys.executable, "-c", str(script_or_code), *args]
        full_env: dict[str, str | None] = {"RDLMPC_RUN_ID": run_id}
        if "zenoh_router" in request.fixturenames:
            full_env["RDLMPC_ZENOH_CONNECT"] = request.getfixturevalue("zenoh_router").endpoint
        full_env.update(env or {})
        spec = ProcessSpec(
            name=name,
            argv=argv,
            env=full_env,
            cwd=str(TESTS_DIR.parent),
            required=required,
            restart=restart,
            max_restarts=max_restarts,
        )
        return supervisor.start(spec)

    return spawn
