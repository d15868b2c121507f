"""The runnable examples in the main entry points' docstrings."""

import doctest

import pytest

import segment
import sims


@pytest.mark.parametrize("entry", [segment.controller_params, sims.rollout, segment.fit_segments],
                         ids=lambda f: f.__qualname__)
def test_docstring_examples_run(entry):
    assert ">>>" in entry.__doc__  # there is an example to run
    finder = doctest.DocTestFinder(recurse=False)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for test in finder.find(entry, entry.__qualname__, globs={}):
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.attempted > 0 and result.failed == 0
