"""Property-based fuzzing of every input parser (the cases of ``scripts/fuzz_parsers.py``, fewer of them):
each mutated file ends in a valid result or an InputError of one line — never another exception.

Derandomized (a fixed sequence of cases), no deadline (the machine is shared; a hang would show as
the test not ending). Huge declared counts are refused by the size check before anything is
allocated (``io/binary_layout.py``); ``test_bad_inputs`` checks that pycolmap is not reached.
"""

from __future__ import annotations

import logging

import pytest
from hypothesis import HealthCheck, given, settings

from script_loader import load_script

fuzz = load_script("fuzz_parsers")

CASES_PER_PARSER = 200


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return fuzz.build_corpus(tmp_path_factory.mktemp("fuzz"))


@pytest.mark.parametrize("parser", fuzz.PARSERS)
def test_parser_ends_in_a_result_or_one_clear_line(corpus, parser):
    logging.disable(logging.WARNING)      # the parsers' warnings about the mutated files
    outcomes = {"ok": 0, "error": 0}

    @settings(max_examples=CASES_PER_PARSER, derandomize=True, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(fuzz.case_strategy(parser, corpus))
    def check(case):
        key, content = case
        outcomes[fuzz.run_case(parser, corpus, key, content)] += 1

    try:
        check()
    finally:
        logging.disable(logging.NOTSET)
    assert outcomes["error"] > 0          # the mutations do break the files
