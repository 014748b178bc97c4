"""Fuzzing tools shared by the fuzz tests: Hypothesis byte mutations, and many examples from Hypothesis's engine.

Light imports only (hypothesis), so a child process that generates fuzz (a publisher) starts fast.
"""
from __future__ import annotations

from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st


@st.composite
def mutated(draw, data: bytes, insert: bool = True) -> bytes:
    """`data` with byte flips, a truncation at a random offset, or inserted bytes (never unchanged).

    insert=False keeps the length (for files whose numbers must not grow, e.g. a config's model size).
    """
    kinds = ["flip", "truncate", "insert"] if insert else ["flip", "truncate"]
    kind = draw(st.sampled_from(kinds))
    buf = bytearray(data)
    if kind == "flip":
        for _ in range(draw(st.integers(1, 4))):
            buf[draw(st.integers(0, len(buf) - 1))] ^= draw(st.integers(1, 255))
    elif kind == "truncate":
        del buf[draw(st.integers(0, len(buf) - 1)):]
    else:
        at = draw(st.integers(0, len(buf)))
        buf[at:at] = draw(st.binary(min_size=1, max_size=64))
    return bytes(buf)


def for_each_example(strategy: st.SearchStrategy, n: int, check) -> int:
    """Call check(example) on `n` examples Hypothesis draws from `strategy` (derandomized: the same examples on
    every run; no shrinking, since a failure is raised at once with its example). Returns the calls made."""
    calls = [0]

    @settings(max_examples=n, derandomize=True, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(strategy)
    def run(example) -> None:
        calls[0] += 1
        check(example)

    run()
    return calls[0]
