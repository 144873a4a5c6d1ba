"""Benchmark: compiling the paper's presets, ours against automata-lib.

For each preset on each game's alphabet, the same language is compiled by
``torchrl_fl.automata.compile_regex`` and by automata-lib 9.2
(``DFA.from_nfa(NFA.from_regex(...), minify=True)``, symbols mapped to single
characters because its regexes take characters only), side by side in one
process, alternating the two. Times are medians over at least ``--repeats``
runs (more for fast calls); ``speedup`` is
automata-lib's time over ours (>= 1 means ours is not slower). State counts
are of the minimal DFAs (automata-lib's may omit the dead state).

Two more sections check the limits of the front end: the time per symbol of
a plain concatenation of 10,000 and of 80,000 symbols (their ratio is about 1
when compiling is linear in the pattern's length), and how long a pattern
whose DFA is exponentially large (``.* l .{20}``: 2**21 states) takes to stop
at the default ``max_states``, next to the time for a DFA of about that many
states that fits (so the limit costs what building its states costs, no more).

Run: ``python benchmarks/bench_compile.py [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import functools
import re
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

from automata.fa.dfa import DFA as LibDFA
from automata.fa.nfa import NFA as LibNFA

from torchrl_fl.automata import StateLimitError, compile_regex, presets
from torchrl_fl.automata.regex import DEFAULT_MAX_STATES


@dataclass
class CompileRow:
    game: str
    preset: str
    pattern_chars: int
    ours_states: int
    lib_states: int
    ours_s: float
    lib_s: float

    @property
    def speedup(self) -> float:
        return self.lib_s / self.ours_s


def median_times(
    repeats: int, ours: Callable[[], object], lib: Callable[[], object]
) -> tuple[float, float, object, object]:
    """Median times of two calls, run alternately (so load hits both alike).

    Runs at least ``repeats`` rounds and, for fast calls, keeps going until
    about 0.3 s have passed (at most 200 rounds).
    """
    times: tuple[list[float], list[float]] = ([], [])
    results: list[object] = [None, None]
    began = time.perf_counter()
    rounds = 0
    while rounds < repeats or (time.perf_counter() - began < 0.3 and rounds < 200):
        for k, fn in enumerate((ours, lib)):
            start = time.perf_counter()
            results[k] = fn()
            times[k].append(time.perf_counter() - start)
        rounds += 1
    return statistics.median(times[0]), statistics.median(times[1]), results[0], results[1]


def to_single_chars(pattern: str, symbols: tuple[str, ...]) -> tuple[str, dict[str, str]]:
    """A preset pattern in automata-lib's syntax: one character per symbol, no blanks."""
    chars = {s: chr(ord("A") + i) for i, s in enumerate(symbols)}

    def replace(match: re.Match) -> str:
        text = match.group()
        return text if text.startswith("{") else chars[text]

    return re.sub(r"\{[^}]*\}|[A-Za-z0-9_-]+", replace, pattern).replace(" ", ""), chars


def lib_compile(pattern: str, input_symbols: set[str]) -> LibDFA:
    return LibDFA.from_nfa(LibNFA.from_regex(pattern, input_symbols=input_symbols), minify=True)


def compile_section(repeats: int) -> list[CompileRow]:
    rows = []
    for game in presets.games():
        symbols = presets.alphabet_for(game).symbols
        for name in presets.applicable(symbols):
            pattern = presets.pattern(name, symbols)
            lib_pattern, chars = to_single_chars(pattern, symbols)
            ours_s, lib_s, ours, lib = median_times(
                repeats,
                functools.partial(compile_regex, pattern, symbols),
                functools.partial(lib_compile, lib_pattern, set(chars.values())),
            )
            rows.append(
                CompileRow(game, name, len(pattern), ours.num_states, len(lib.states), ours_s,
                           lib_s)
            )
    return rows


def print_compile_table(rows: list[CompileRow]) -> None:
    header = (f"{'game':<26}{'preset':<22}{'chars':>6}{'states':>8}{'lib st':>8}"
              f"{'ours ms':>10}{'lib ms':>10}{'speedup':>9}")
    print("Compile time: torchrl_fl.compile_regex vs automata-lib 9.2 (median)")
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r.game:<26}{r.preset:<22}{r.pattern_chars:>6}{r.ours_states:>8}"
              f"{r.lib_states:>8}{r.ours_s * 1e3:>10.2f}{r.lib_s * 1e3:>10.2f}"
              f"{r.speedup:>8.2f}x")
    total_ours = sum(r.ours_s for r in rows)
    total_lib = sum(r.lib_s for r in rows)
    print(f"{'total':<62}{total_ours * 1e3:>10.2f}{total_lib * 1e3:>10.2f}"
          f"{total_lib / total_ours:>8.2f}x")
    slower = [r for r in rows if r.speedup < 1.0]
    print(f"rows where ours is slower: {len(slower)} of {len(rows)}"
          + "".join(f"\n  {r.game} {r.preset}: {r.speedup:.2f}x" for r in slower))


def best_time(repeats: int, fn: Callable[[], object]) -> float:
    """Fastest of ``repeats`` runs (the least disturbed by other load)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def concat_scaling(repeats: int, sizes: tuple[int, int] = (10_000, 80_000)) -> None:
    symbols = ("n", "f", "r", "l")
    print("\nPlain concatenation 'l r l r ...' (fastest of runs): time per symbol")
    per_symbol = []
    for n in sizes:
        pattern = " ".join(["l", "r"] * (n // 2))
        seconds = best_time(repeats, functools.partial(compile_regex, pattern, symbols))
        states = compile_regex(pattern, symbols).num_states
        per_symbol.append(seconds / n)
        print(f"  {n:>7} symbols: {seconds:7.3f} s, {seconds / n * 1e6:6.2f} us/symbol, "
              f"{states} states")
    print(f"  ratio of time per symbol, {sizes[1]} / {sizes[0]}: "
          f"{per_symbol[1] / per_symbol[0]:.2f} (1 = linear, {sizes[1] // sizes[0]} = quadratic)")


def _stops(pattern: str, symbols: tuple[str, ...]) -> StateLimitError:
    try:
        compile_regex(pattern, symbols)
    except StateLimitError as err:
        return err
    raise AssertionError(f"{pattern!r} compiled within the default limit")


def limit_section(repeats: int) -> None:
    symbols = ("l", "r")
    blow_up = ".* l .{20}"
    fits = ".* l .{15}"  # 2**16 = 65,536 states: within the default limit
    print(f"\nState limit (default max_states={DEFAULT_MAX_STATES}), fastest of runs")
    stop_s = best_time(repeats, functools.partial(_stops, blow_up, symbols))
    err = _stops(blow_up, symbols)
    fit_s = best_time(repeats, functools.partial(compile_regex, fits, symbols))
    fit_states = compile_regex(fits, symbols).num_states
    print(f"  {blow_up!r:<16} stops in {stop_s:6.2f} s at {err.states} states "
          f"(blames {err.part!r} at position {err.position}); its DFA has 2**21 = 2097152")
    print(f"  {fits!r:<16} compiles in {fit_s:6.2f} s to {fit_states} states: "
          f"{stop_s / err.states * 1e6:.1f} vs {fit_s / fit_states * 1e6:.1f} us per state")
    dense = ".* l{10000}"  # few states, each holding up to 10,000 NFA states
    dense_s = best_time(repeats, functools.partial(compile_regex, dense, symbols))
    print(f"  {dense!r:<16} compiles in {dense_s:6.2f} s to "
          f"{compile_regex(dense, symbols).num_states} states")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="runs per measurement")
    args = parser.parse_args(argv)
    print_compile_table(compile_section(args.repeats))
    concat_scaling(args.repeats)
    limit_section(args.repeats)
    # Further sections (e.g. embedding time per preset DFA) are called from here.


if __name__ == "__main__":
    main()
