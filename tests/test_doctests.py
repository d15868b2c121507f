"""The runnable examples in the main entry points' docstrings."""

import doctest

import pytest

import segment
import sims
import tentacle


@pytest.mark.parametrize("entry", [segment.controller_params, sims.rollout, segment.fit_segments, tentacle],
                         ids=lambda f: getattr(f, "__qualname__", f.__name__))
def test_docstring_examples_run(entry):
    assert ">>>" in entry.__doc__  # there is an example to run
    finder = doctest.DocTestFinder(recurse=False)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for test in finder.find(entry, getattr(entry, "__qualname__", entry.__name__), globs={}):
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.attempted > 0 and result.failed == 0
