"""Test configuration.

Property tests are reproducible in CI (derandomized), exploratory elsewhere; HYPOTHESIS_PROFILE picks
any registered profile.  The `cli` fixture runs the command line in-process, through
`heapflow.cli.main`, and shows what a user's terminal would (a few subprocess smoke tests run the
installed console script itself: tests/test_cli.py, tests/test_reliability.py).
"""

from __future__ import annotations

import os
import sys

# OpenBLAS's threads, on a machine whose cores are busy, make the small LAPACK calls of these tests
# (expm of small matrices, the LU of a BDF step, least-squares fits) wait on each other: measured on
# 2 cores under load, tests/test_steady.py's two property tests took 23.5 s with them and 0.75 s
# without.  Set before numpy is imported; inherited by the subprocesses and dask workers.
if "numpy" not in sys.modules:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import contextlib
import logging
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import settings

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("HYPOTHESIS_PROFILE"):
    settings.load_profile(os.environ["HYPOTHESIS_PROFILE"])
elif os.environ.get("CI"):
    settings.load_profile("ci")


@dataclass(frozen=True)
class CliResult:
    """What `heapflow ARGS` gives: its exit status and what it wrote to stdout and stderr."""

    returncode: int
    stdout: str
    stderr: str

    def assert_refused(self, fragment: str) -> None:
        """Refused as bad input: exit status 2, one line on stderr starting with the program's name
        and containing `fragment`, no traceback."""
        assert self.returncode == 2, self.stderr
        assert "Traceback" not in self.stderr
        lines = self.stderr.strip().splitlines()
        assert len(lines) == 1, self.stderr
        assert fragment in lines[0], self.stderr
        assert lines[0].startswith("heapflow"), self.stderr


#: Python's own warning filters (as in a fresh `python -m heapflow`; pytest's, which turn a
#: RuntimeWarning into an error, are set aside: a warning the command would print is printed).
_PYTHON_DEFAULT_FILTERS = (
    ("ignore", DeprecationWarning),
    ("ignore", PendingDeprecationWarning),
    ("ignore", ImportWarning),
    ("ignore", ResourceWarning),
)


@contextlib.contextmanager
def _as_a_terminal_would_show() -> Iterator[list[str]]:
    """Collect the warnings and the log records a fresh interpreter would print on stderr."""
    shown: list[str] = []

    class _LastResort(logging.Handler):  # logging's last-resort handler: WARNING and above, to stderr
        def emit(self, record: logging.LogRecord) -> None:
            shown.append(self.format(record) + "\n")

    handler = _LastResort(logging.WARNING)
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.resetwarnings()
            warnings.simplefilter("default")
            for action, category in _PYTHON_DEFAULT_FILTERS:
                warnings.simplefilter(action, category)
            yield shown
        shown.extend(warnings.formatwarning(w.message, w.category, w.filename, w.lineno, w.line) for w in caught)
    finally:
        root.removeHandler(handler)


def invoke(capfd: pytest.CaptureFixture[str], *args: str, cwd: Path | None = None) -> CliResult:
    """`heapflow ARGS` in this process: the exit status is main's return value or the SystemExit code
    (argparse's refusals), stdout and stderr are captured at the file descriptors (so a C library's
    message counts too), and any other exception escapes, failing the test as a traceback would."""
    from heapflow.cli import main

    capfd.readouterr()  # drop whatever came before
    with contextlib.chdir(cwd) if cwd is not None else contextlib.nullcontext():
        with _as_a_terminal_would_show() as shown:
            try:
                code = main(list(args))
            except SystemExit as exc:
                if exc.code is None or isinstance(exc.code, int):
                    code = exc.code or 0
                else:  # sys.exit("message"): Python prints it and exits with 1
                    print(exc.code, file=sys.stderr)
                    code = 1
    out, err = capfd.readouterr()
    return CliResult(code, out, err + "".join(shown))


@pytest.fixture
def cli(capfd: pytest.CaptureFixture[str]) -> Callable[..., CliResult]:
    """`cli("run", "lead-beads", ..., cwd=path)`: the command line in-process (see `invoke`)."""

    def call(*args: str, cwd: Path | None = None) -> CliResult:
        return invoke(capfd, *args, cwd=cwd)

    return call


@pytest.fixture(scope="module")
def steady_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A steady profile's file of lead-beads at 20 cells, one per test module."""
    from heapflow import load_scene
    from heapflow.analysis import steady_profile
    from heapflow.io import write_netcdf

    path = tmp_path_factory.mktemp("steady") / "s.nc"
    write_netcdf(steady_profile(load_scene("lead-beads", overrides={"numerics.nx": 20})), path)
    return path
