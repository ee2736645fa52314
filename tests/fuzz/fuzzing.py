"""What every fuzz target shares: repeatable Hypothesis settings, the example counts, a
per-input CPU limit, and strategies that mutate real seed files and split byte streams.

A target is one `check(input)` function that raises AssertionError for a finding, made into
three tests by `fuzz_tests`:

    test_reader, test_reader_ci, test_reader_long = fuzz_tests(my_inputs(), check)

`test_reader` runs FAST_EXAMPLES inputs in the default run and `test_reader_ci`
(`@pytest.mark.slow`, so in CI's `make test`) CI_EXAMPLES, both derandomized (the same inputs
on every run, so CI is repeatable); `test_reader_long` (`@pytest.mark.fuzz_long`, `make fuzz`)
runs LONG_EXAMPLES in LONG_SHARDS shards, shard k seeded with k (repeatable too, and the shards
can run in parallel: `pytest 'tests/fuzz/test_x.py::test_reader_long[3]'`). No example
database. Each input must finish within
MAX_INPUT_CPU_S of CPU time (CPU, not wall: the machines are shared; the lesser of two runs when
the first is over). A run prints one line:
target, inputs, seconds, slowest input. NAVTEST_FUZZ_EXAMPLES overrides FAST_EXAMPLES.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from typing import TypeVar

import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from tests.conftest import DATA

T = TypeVar("T")

FAST_EXAMPLES = int(os.environ.get("NAVTEST_FUZZ_EXAMPLES", "300"))
CI_EXAMPLES = 3000
LONG_EXAMPLES = 100_000
LONG_SHARDS = 20
MAX_INPUT_CPU_S = 1.0


def fuzz_settings(examples: int, *, derandomize: bool = True) -> settings:
    """Hypothesis settings of a fuzz run of `examples` inputs: derandomized (or seeded by the
    caller), no database, no deadline (the CPU limit is checked by `fuzz_tests`), no health
    check on slow data."""
    return settings(
        max_examples=examples,
        derandomize=derandomize,
        database=None,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        print_blob=True,
    )


def fuzz_tests(
    inputs: st.SearchStrategy[T],
    check: Callable[[T], None],
    *,
    fast: int = FAST_EXAMPLES,
    ci: int = CI_EXAMPLES,
    long: int = LONG_EXAMPLES,
) -> tuple[Callable[[], None], Callable[[], None], Callable[[int], None]]:
    """(default-run test, slow-marked CI test, sharded fuzz_long test) running `check` on
    `fast` / `ci` / `long` inputs."""
    name = getattr(check, "__name__", "fuzz")

    def run(n: int, shard: int | None = None) -> None:
        seen = {"inputs": 0, "worst_s": 0.0}

        def cpu_s(x: T) -> float:
            t = time.process_time()
            check(x)
            return time.process_time() - t

        def one(x: T) -> None:
            dt = cpu_s(x)
            if dt > MAX_INPUT_CPU_S:
                # once more: on a loaded VM one measurement can come out at 2x (seen at load
                # 10-30 in `make fuzz`, fast on Hypothesis' replay); a slow input is slow twice
                dt = min(dt, cpu_s(x))
            seen["inputs"] += 1
            seen["worst_s"] = max(seen["worst_s"], dt)
            assert dt <= MAX_INPUT_CPU_S, f"one input took {dt:.2f} s of CPU"

        test = given(inputs)(one)
        test = fuzz_settings(n, derandomize=shard is None)(test)
        if shard is not None:
            test = seed(shard)(test)
        t0 = time.perf_counter()
        test()
        label = name if shard is None else f"{name}[{shard}]"
        print(
            f"\nfuzz {label}: {seen['inputs']} inputs in {time.perf_counter() - t0:.1f} s, "
            f"slowest {seen['worst_s'] * 1000:.1f} ms CPU"
        )

    def test_fast() -> None:
        run(fast)

    @pytest.mark.slow
    @pytest.mark.timeout(1200)
    def test_ci() -> None:
        run(ci)

    @pytest.mark.fuzz_long
    @pytest.mark.timeout(3600)
    @pytest.mark.parametrize("shard", range(LONG_SHARDS))
    def test_long(shard: int) -> None:
        run(-(-long // LONG_SHARDS), shard)

    return test_fast, test_ci, test_long


def seed_files(*patterns: str) -> list[bytes]:
    """Contents of the real captures under ../shared/data matching the glob patterns (e.g.
    "gpsd/*.log"); empty when the captures are absent (then the targets use only their
    synthetic inputs)."""
    if not DATA.is_dir():
        return []
    out: list[bytes] = []
    for pat in patterns:
        out += [p.read_bytes() for p in sorted(DATA.glob(pat)) if p.is_file()]
    return out


@st.composite
def mutated(draw: st.DrawFn, seeds: Sequence[bytes], *, max_edits: int = 12) -> bytes:
    """A seed, cut to a random window, then changed by up to `max_edits` edits: a byte set,
    a bit flipped, bytes inserted or deleted, a piece duplicated or cut out."""
    data = bytearray(draw(st.sampled_from(list(seeds))))
    if len(data) > 4096:
        a = draw(st.integers(0, len(data) - 1))
        data = data[a : a + draw(st.integers(1, 4096))]
    for _ in range(draw(st.integers(0, max_edits))):
        if not data:
            data += draw(st.binary(min_size=1, max_size=8))
            continue
        i = draw(st.integers(0, len(data) - 1))
        op = draw(st.integers(0, 5))
        if op == 0:
            data[i] = draw(st.integers(0, 255))
        elif op == 1:
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == 2:
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == 3:
            del data[i : i + draw(st.integers(1, 16))]
        elif op == 4:
            j = draw(st.integers(i, min(len(data), i + 64)))
            data[j:j] = data[i:j]
        else:
            data = data[: i + 1]
    return bytes(data)


@st.composite
def chunked(draw: st.DrawFn, data: bytes, *, max_chunk: int = 600) -> list[bytes]:
    """`data` cut into pieces of 1..max_chunk bytes (and some empty ones)."""
    out: list[bytes] = []
    pos = 0
    while pos < len(data):
        k = draw(st.integers(0, max_chunk))
        out.append(data[pos : pos + k])
        pos += k
    return out
