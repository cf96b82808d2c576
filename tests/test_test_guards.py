"""The suite's own guards (tests/conftest.py): a test that leaks a thread or an asyncio task must fail.

Nothing else proves the guards bite, and a guard that silently stopped working would let every
leaking driver test pass. Each case runs an inner pytest in a subprocess with a copy of the repo's
conftest and the repo's pytest settings (asyncio auto mode: the task guard is an async fixture).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def inner(pytester):
    """A pytester tree shaped like the repo: conftest.py in tests/, bench.toml beside it (the conftest
    reads it from its parent's parent), the repo's asyncio settings."""
    tests = pytester.path / "tests"
    tests.mkdir()
    (tests / "conftest.py").write_text((REPO / "tests" / "conftest.py").read_text())
    (pytester.path / "bench.toml").write_text((REPO / "bench.toml").read_text())
    pytester.makeini("[pytest]\nasyncio_mode = auto\nasyncio_default_fixture_loop_scope = function\n"
                     "timeout = 60\ntestpaths = tests\n")

    def run(name: str, source: str):
        (tests / f"{name}.py").write_text(source)
        return pytester.runpytest_subprocess("-p", "no:cacheprovider", "-rA", f"tests/{name}.py", timeout=120)

    return run


# The leaked thread waits on an event that module teardown sets: it outlives the test (so the guard
# sees it) but not the inner process, which would otherwise wait for it forever at exit.
THREAD_LEAK = '''
import threading

release = threading.Event()


def teardown_module():
    release.set()


def test_leaves_thread_running():
    threading.Thread(target=release.wait, name={name!r}, daemon=False).start()
'''


def test_leaked_non_daemon_thread_fails_the_test_naming_it(inner):
    r = inner("test_thread_leak", THREAD_LEAK.format(name="leaky-worker"))
    # the body passed; the guard's teardown turns it into an error that names the thread
    r.assert_outcomes(passed=1, errors=1)
    out = r.stdout.str()
    assert "test leaked threads: ['leaky-worker']" in out, out
    assert re.search(r"ERROR tests/test_thread_leak.py::test_leaves_thread_running", out), out


def test_leaked_asyncio_task_fails_the_test_naming_its_coroutine(inner):
    r = inner("test_task_leak", '''
import asyncio


async def leaky_poller():
    await asyncio.sleep(30)


async def test_leaves_task_pending():
    asyncio.get_running_loop().create_task(leaky_poller(), name="leaky-task")
''')
    r.assert_outcomes(passed=1, errors=1)
    out = r.stdout.str()
    # the guard reports the pending task's coroutine (its repr names the coroutine function); the
    # task's own name ("leaky-task") is not in the message
    assert re.search(r"test leaked asyncio tasks: \[<coroutine object leaky_poller at 0x[0-9a-f]+>\]", out), out
    assert re.search(r"ERROR tests/test_task_leak.py::test_leaves_task_pending", out), out


def test_clean_tests_pass(inner):
    # what a well-behaved test does: threads joined, tasks awaited or cancelled, daemon library threads
    # with the persistent names left alone
    r = inner("test_clean", '''
import asyncio
import threading


def test_joined_thread():
    t = threading.Thread(target=lambda: None, name="short-lived")
    t.start()
    t.join()


async def test_awaited_and_cancelled_tasks():
    assert await asyncio.create_task(asyncio.sleep(0, result=7)) == 7
    t = asyncio.create_task(asyncio.sleep(30))
    await asyncio.sleep(0)
    t.cancel()
    await asyncio.gather(t, return_exceptions=True)


def test_thread_that_ends_soon_after_the_test():
    # the guard gives threads 2 s to wind down (an executor shutting down, a reader seeing EOF)
    threading.Thread(target=lambda: __import__("time").sleep(0.3), name="winding-down").start()


async def test_default_executor_thread_is_persistent():
    # asyncio's default executor keeps its workers ("asyncio_0") for the loop's life
    assert await asyncio.get_running_loop().run_in_executor(None, lambda: 5) == 5
''')
    r.assert_outcomes(passed=4)


EXEMPT_LOOKALIKES = ("Dummy-7", "ThreadPoolExecutor-0_3", "asyncio_4", "grpc-worker", "zenoh-rx")


# Only daemon threads of library names, and the event loop's own executor workers, are exempt: a
# NON-daemon thread merely named like a library's is a leak like any other.
def test_leaked_non_daemon_thread_with_a_library_name_is_caught(inner):
    src = ["import threading", "", "release = threading.Event()", "", "", "def teardown_module():",
           "    release.set()", ""]
    for i, name in enumerate(EXEMPT_LOOKALIKES):
        src += ["", f"def test_leak_{i}():",
                f"    threading.Thread(target=release.wait, name={name!r}, daemon=False).start()", ""]
    r = inner("test_named_leak", "\n".join(src))
    out = r.stdout.str()
    outcomes = r.parseoutcomes()
    assert outcomes.get("passed") == len(EXEMPT_LOOKALIKES), out  # every body ran
    escaped = [name for i, name in enumerate(EXEMPT_LOOKALIKES)
               if f"ERROR tests/test_named_leak.py::test_leak_{i}" not in out]
    assert not escaped, f"leaked non-daemon threads not reported: {escaped}"
