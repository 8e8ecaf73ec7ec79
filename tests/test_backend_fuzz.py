"""Fuzzing g2o files through `vslam optimize`: random tokens, mutated and truncated lines either optimise (exit 0)
or end in one clear error line naming the file (exit 2); never a traceback."""

from __future__ import annotations

import contextlib
import io
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vslam.cli import main

SE2_INFO = "44.7 0 0 44.7 0 44.7"
SE3_INFO = " ".join("100" if r == c else "0" for r in range(6) for c in range(r, 6))
VALID = [
    "VERTEX_SE2 0 0 0 0", "VERTEX_SE2 1 1 0 0.1", "VERTEX_SE2 2 2 0 0.2",
    f"EDGE_SE2 0 1 1 0 0.1 {SE2_INFO}", f"EDGE_SE2 1 2 1 0 0.1 {SE2_INFO}", f"EDGE_SE2 0 2 2 0 0.2 {SE2_INFO}",
    "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1", "VERTEX_SE3:QUAT 1 1 0 0 0 0 0 1",
    f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {SE3_INFO}", "FIX 0", "VERTEX2 0 0 0 0", f"EDGE2 0 1 1 0 0 {SE2_INFO}",
]
TOKENS = st.one_of(
    st.integers(-3, 12).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["nan", "-inf", "1e308", "-1e308", "0", "-0", "1e-320", "0x10", "", "EDGE_SE2", "FIX",
                     "VERTEX_SE3:QUAT", "#", "é", "1_000", "٣"]),
    st.text(min_size=1, max_size=6),
)


@st.composite
def g2o_lines(draw) -> str:
    """A g2o-ish line: a valid one mutated (a token replaced, inserted or dropped, the line truncated) or tokens."""
    if draw(st.booleans()):
        tokens = draw(st.sampled_from(VALID)).split()
        for _ in range(draw(st.integers(0, 3))):
            action = draw(st.sampled_from(["replace", "insert", "drop", "truncate"]))
            at = draw(st.integers(0, max(len(tokens) - 1, 0)))
            if action == "replace" and tokens:
                tokens[at] = draw(TOKENS)
            elif action == "insert":
                tokens.insert(at, draw(TOKENS))
            elif action == "drop" and tokens:
                tokens.pop(at)
            elif action == "truncate":
                tokens = tokens[:at]
        return " ".join(tokens)
    return " ".join(draw(st.lists(TOKENS, max_size=12)))


OUTCOMES: dict[int, int] = {}  # exit status -> examples, for the check below


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(g2o_lines(), st.sampled_from(VALID)), max_size=8), st.booleans())
def test_fuzzed_g2o_files_optimise_or_exit_2_with_one_line(lines: list[str], strict: bool) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fuzz.g2o"
        path.write_bytes("\n".join(lines).encode("utf-8", "surrogatepass") + b"\n")
        out, err = io.StringIO(), io.StringIO()
        argv = ["optimize", str(path), "--max-iterations", "3", "--report"] + (["--strict"] if strict else [])
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(argv)
    OUTCOMES[code] = OUTCOMES.get(code, 0) + 1
    assert code in (0, 2)
    errors = [line for line in err.getvalue().splitlines() if line.startswith("vslam: error:")]
    if code == 2:
        assert len(errors) == 1 and str(path) in errors[0], err.getvalue()
        assert len(err.getvalue().strip().splitlines()) <= 3  # the error, after at most a warning or two
    else:
        assert not errors and "final cost" in out.getvalue()


def test_the_fuzzing_reached_both_outcomes() -> None:
    # Runs after the fuzz test (file order): random lines must not all fail, nor all pass.
    if not OUTCOMES:
        test_fuzzed_g2o_files_optimise_or_exit_2_with_one_line()
    assert OUTCOMES.get(0, 0) >= 10 and OUTCOMES.get(2, 0) >= 10, OUTCOMES
