import os
import shutil
from pathlib import Path

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("RERUN_ANALYTICS", "0")


def _test_xla_flags() -> str:
    """The suite's XLA flags (every worker and every process a test starts inherits them).

    Two host devices, as the CLI configures on a 2-core machine, so the tests exercise the
    sharded rollout path (batches of >= 512 actuators) as well as the single-device one.

    And XLA:CPU's older fusion emitters for every program (``segment._xla``: the fit's
    programs ask for them anyway; the commands' rollouts keep XLA's default). The suite is
    mostly compiling, and the older emitters compile its programs in less time (measured:
    docs/benchmarks.md). The whole suite passes under either, and the main job's end-to-end
    test runs with the commands' own XLA configuration.
    """
    from segment.internal import OLDER_FUSION_EMITTERS, older_fusion_emitters_known

    flags = "--xla_force_host_platform_device_count=2"
    if older_fusion_emitters_known():
        flags += "".join(f" --{name}={str(value).lower()}" for name, value in OLDER_FUSION_EMITTERS.items())
    return flags


os.environ.setdefault("XLA_FLAGS", _test_xla_flags())
#: Compiled programs kept between runs of the suite (never in ~/.cache): the suite spends much
#: of its CPU compiling, and a second run reads most of it back (measured: docs/benchmarks.md).
#: A fresh clone, as CI, starts empty; ``pytest --cache-clear`` empties it, and
#: ``TENTACLE_JAX_CACHE=DIR`` (or ``off``) picks another. Bounded as a command's cache is: the
#: ``use_compilation_cache`` below looks at its size hourly
#: (``tentacle._compile.trim_compilation_cache_now_and_then``).
SUITE_CACHE = Path(__file__).resolve().parent.parent / ".pytest_cache" / "tentacle-jax"
os.environ.setdefault("TENTACLE_JAX_CACHE", str(SUITE_CACHE))


def pytest_configure(config):
    if not hasattr(config, "workerinput") and config.getoption("cacheclear", default=False):
        # before any worker starts (xdist starts them at session start)
        shutil.rmtree(SUITE_CACHE, ignore_errors=True)
    # The tests' own processes keep their compiled programs in the suite's cache too, as a
    # command does, so a program compiled by one process (a worker, a CLI subprocess) is not
    # compiled again by another.
    from tentacle.cli import use_compilation_cache

    use_compilation_cache()


class Result:
    """What a command left: its exit status and its output."""

    def __init__(self, returncode, out, err):
        self.returncode, self.stdout, self.stderr = returncode, out, err


@pytest.fixture
def cli(capsys, monkeypatch):
    """The command in this process (``cli.main``): the same parser, handlers and exit codes,
    without a fresh interpreter and JAX start per case. argparse's own errors exit 2 too.

    During the call the command sees ``TENTACLE_JAX_CACHE=off``, so it leaves the session's
    JAX configuration (the suite's cache, set up once) untouched; a process the test itself
    starts before or after the call keeps the suite's cache."""

    def call(*args):
        capsys.readouterr()
        with monkeypatch.context() as during:
            during.setenv("TENTACLE_JAX_CACHE", "off")
            try:
                from tentacle.cli import main

                code = main(list(args))
            except SystemExit as exc:
                code = exc.code
        out, err = capsys.readouterr()
        return Result(code, out, err)

    return call
