"""Coverage-guided fuzz of the problem reader with atheris (optional; not run by pytest).

    python tests/fuzz_atheris.py -max_total_time=60 CORPUS_DIR   (seed it with tests/data/*.json)

Any exception other than ProblemError from ``problem_from_dict(json.loads(bytes))`` (after the
reader's own JSON parse rules) is a crash that atheris reports with the input."""

import sys

import atheris

with atheris.instrument_imports():
    import json

    from jaxlns.problem import ProblemError, _reject_constant, problem_from_dict



def one_input(data: bytes) -> None:
    try:
        doc = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except (ValueError, RecursionError):
        return
    try:
        p = problem_from_dict(doc, source="fuzz.json")
    except ProblemError as e:
        assert "\n" not in str(e)
        return
    assert problem_from_dict(json.loads(p.to_json())).to_json() == p.to_json()


if __name__ == "__main__":
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()
