"""State-conditioned patterns: guards, propositions, LabeledDFA and the safety game.

Oracles are independent of the compiler: Python ``re`` over a one-character
encoding of each (action, minterm) step, minterms enumerated by brute force
over every assignment of the declared propositions, and the safety game
checked by enumerating every memoryless strategy.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import pickle
import random
import re

import numpy as np
import pytest

from torchrl_fl.automata import (
    ActionAlphabet,
    LabeledDFA,
    PropositionError,
    Propositions,
    RegexSyntaxError,
    UnknownPropositionError,
    compile_guarded,
    compile_regex,
    presets,
)
from torchrl_fl.automata.labeled import winning_mask
from torchrl_fl.errors import TorchrlFLError

ACTIONS = ("a", "b", "c")


# ------------------------------------------------------------ the oracle
def _possible(names, exclusive, one_of):
    """Every full assignment meeting the declarations, by brute force."""
    out = []
    for values in itertools.product((False, True), repeat=len(names)):
        v = dict(zip(names, values, strict=True))
        if all(sum(v[n] for n in g) <= 1 for g in exclusive) and all(
            sum(v[n] for n in g) == 1 for g in one_of
        ):
            out.append(v)
    return out


def _random_guard(rng, names, depth=0):
    """(our syntax, a Python predicate over a dict of values)."""
    roll = rng.random()
    if depth > 2 or roll < 0.4:
        n = rng.choice(names)
        return n, lambda v, n=n: v[n]
    if roll < 0.6:
        text, f = _random_guard(rng, names, depth + 1)
        return f"!{text}" if text[0] != "(" or rng.random() < 0.5 else f"!({text})", (
            lambda v, f=f: not f(v)
        )
    op = rng.choice(["&", "|"])
    (t1, f1), (t2, f2) = _random_guard(rng, names, depth + 1), _random_guard(rng, names, depth + 1)
    if op == "&":
        return f"({t1} & {t2})", lambda v, f1=f1, f2=f2: f1(v) and f2(v)
    return f"({t1} | {t2})", lambda v, f1=f1, f2=f2: f1(v) or f2(v)


def _random_pattern(rng, names, depth=0):
    """(our syntax, the set of (action, predicate) steps as an re builder)."""
    roll = rng.random()
    if depth > 3 or roll < 0.35:  # one step
        kind = rng.random()
        if kind < 0.3:
            actions = [rng.choice(ACTIONS)]
            head = actions[0]
        elif kind < 0.5:
            actions = list(ACTIONS)
            head = "."
        else:
            actions = sorted(rng.sample(ACTIONS, rng.randint(1, 2)))
            head = "[" + " ".join(actions) + "]"
        if rng.random() < 0.6:
            guard, pred = _random_guard(rng, names)
            if head == "." and rng.random() < 0.5:
                return f"<{guard}>", ("step", tuple(actions), pred)
            return f"{head}<{guard}>", ("step", tuple(actions), pred)
        return head, ("step", tuple(actions), lambda v: True)
    if roll < 0.6:
        parts = [_random_pattern(rng, names, depth + 1) for _ in range(rng.randint(2, 3))]
        return " ".join(f"({p})" for p, _ in parts), ("concat", [t for _, t in parts])
    if roll < 0.8:
        parts = [_random_pattern(rng, names, depth + 1) for _ in range(2)]
        return " | ".join(f"({p})" for p, _ in parts), ("union", [t for _, t in parts])
    inner, tree = _random_pattern(rng, names, depth + 1)
    q = rng.choice(["*", "+", "?", "{2}", "{1,2}"])
    return f"({inner}){q}", ("repeat", tree, q)


def _to_re(tree, steps):
    """``steps``: list of (action, values) -> its character; ``tree`` -> a Python regex."""
    kind = tree[0]
    if kind == "step":
        chars = [c for (action, values), c in steps.items()
                 if action in tree[1] and tree[2](dict(values))]
        return "[" + "".join(re.escape(c) for c in chars) + "]" if chars else "(?!)"
    if kind == "concat":
        return "".join(f"(?:{_to_re(t, steps)})" for t in tree[1])
    if kind == "union":
        return "|".join(f"(?:{_to_re(t, steps)})" for t in tree[1])
    return f"(?:{_to_re(tree[1], steps)}){tree[2]}"


@pytest.mark.parametrize("seed", range(12))
def test_compiled_dfa_matches_python_re_on_random_guarded_patterns(seed):
    rng = random.Random(seed)
    k = rng.randint(1, 4)
    names = [f"p{i}" for i in range(k)]
    exclusive = [rng.sample(names, 2)] if k >= 2 and rng.random() < 0.5 else []
    props = Propositions(names, exclusive=exclusive)
    full = _possible(names, exclusive, [])
    for _ in range(6):
        text, tree = _random_pattern(rng, names)
        ldfa = compile_guarded(".* " + f"({text})", ACTIONS, props)
        # the alphabet: only used propositions, only their possible minterms
        used = {n for n in names if re.search(rf"\b{n}\b", text)}
        assert set(ldfa.used) == used
        projected = {tuple(v[n] for n in ldfa.used) for v in full}
        assert set(ldfa.minterms) == projected
        assert ldfa.dfa.is_minimal()
        # one character per (action, full assignment) step
        steps = {}
        for action in ACTIONS:
            for v in full:
                steps[(action, tuple(sorted(v.items())))] = chr(0x100 + len(steps))
        oracle = re.compile(f"(?:.*)(?:{_to_re(tree, steps)})", re.DOTALL)
        keys = list(steps)
        for _ in range(60):
            word = [rng.choice(keys) for _ in range(rng.randint(0, 7))]
            expected = oracle.fullmatch("".join(steps[s] for s in word)) is not None
            labelled = [(a, {n for n, x in values if x}) for a, values in word]
            assert ldfa.accepts(labelled) == expected, (text, word)


def test_intersection_and_complement_over_steps():
    props = Propositions(["x", "y"])
    ldfa = compile_guarded(".* f<x> & ~(.* f<y>)", ["n", "f"], props)
    for x, y in itertools.product((False, True), repeat=2):
        labels = {n for n, v in (("x", x), ("y", y)) if v}
        assert ldfa.accepts([("f", labels)]) == (x and not y)
        assert not ldfa.accepts([("n", labels)])


def test_guard_binds_tighter_than_quantifier_and_a_blank_makes_a_step():
    props = Propositions(["x"])
    ldfa = compile_guarded("f<x>{2}", ["n", "f"], props)
    assert ldfa.accepts([("f", {"x"}), ("f", {"x"})])
    assert not ldfa.accepts([("f", {"x"}), ("f", set())])
    spaced = compile_guarded("f <x>", ["n", "f"], props)  # f, then any action under x
    assert spaced.accepts([("f", set()), ("n", {"x"})])
    assert not spaced.accepts([("f", {"x"})])


def test_unguarded_patterns_give_todays_dfas():
    props = Propositions(["x", "y"])
    for pattern in [".* (l r){2}", ".* (l{4} | r{4})", "~(. .) & .* l", "[^l] r*"]:
        assert compile_guarded(pattern, ["n", "l", "r"], props).dfa == compile_regex(
            pattern, ["n", "l", "r"]
        )


# DFAs of the action-only presets before state-conditioned constraints existed
# (sha256 of symbols, start, accepting and the table, computed on commit bed2fa2).
_PRESET_HASHES = {
    ("breakout", "no-1d-dithering"): "e1aa1060fd73284e",
    ("breakout", "no-1d-overactuating"): "b128d1478ec5cd17",
    ("minatar", "no-1d-dithering"): "f6398d8fccb1fab0",
    ("minatar", "no-1d-overactuating"): "03f738038d7de194",
    ("minatar", "no-2d-dithering"): "c5f0c2955636cc46",
    ("minatar", "no-2d-overactuating"): "148de6c190f4c28e",
    ("seaquest", "no-1d-dithering"): "4770d198f1544932",
    ("seaquest", "no-1d-overactuating"): "cb4d9abcf46236fd",
    ("seaquest", "no-2d-dithering"): "205beb33c11a477c",
    ("seaquest", "no-2d-overactuating"): "3e69597d7696598f",
}
_ALPHABETS = {
    "breakout": ["n", "f", "r", "l"],
    "minatar": ["n", "l", "u", "r", "d", "f"],
    "seaquest": ["n", "f", "u", "r", "l", "d", "ur", "ul", "dr", "dl"],
}


@pytest.mark.parametrize("game, name", sorted(_PRESET_HASHES))
def test_action_only_preset_dfas_are_unchanged(game, name):
    d = presets.build(name, _ALPHABETS[game])
    digest = hashlib.sha256(
        repr((d.symbols, d.start, sorted(d.accepting))).encode() + d.transitions.tobytes()
    ).hexdigest()[:16]
    assert digest == _PRESET_HASHES[game, name]


# ------------------------------------------------------------ propositions
def test_exclusive_and_one_of_leave_impossible_minterms_out():
    props = Propositions(["l", "m", "r", "x"], one_of=[["l", "m", "r"]])
    assert props.minterms(["l", "m"]) == ((False, False), (False, True), (True, False))
    assert props.minterms(["l", "m", "r"]) == (
        (False, False, True), (False, True, False), (True, False, False)
    )
    ldfa = compile_guarded(".* f<l | m>", ["n", "f"], props)
    assert ldfa.num_labels == 3 and ldfa.dfa.num_symbols == 6


def test_unused_propositions_cost_nothing():
    few = compile_guarded(".* f<p0>", ["n", "f"], Propositions(["p0"]))
    many = compile_guarded(".* f<p0>", ["n", "f"], Propositions([f"p{i}" for i in range(40)]))
    assert few.dfa == many.dfa and many.num_labels == 2


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(names=["a", "b"], one_of=[["a"], ["b"]], exclusive=[["a", "b"]]),
         "no assignment"),
        (dict(names=["a", "b"], one_of=[["a"]], exclusive=[["a", "b"]]), "'b' can never be true"),
        (dict(names=["a", "a"]), "Duplicate proposition 'a'"),
        (dict(names=["a", "b"], exclusive=[["a", "c"]]), "Unknown proposition 'c'"),
        (dict(names=["a", "true"]), "'true' and 'false'"),
        (dict(names=["a b"]), "Invalid proposition 'a b'"),
        (dict(names=["a", "b"], exclusive=[["a"]]), "at least 2"),
    ],
)
def test_bad_declarations_are_clear_errors(kwargs, match):
    names = kwargs.pop("names")
    with pytest.raises(PropositionError if "proposition 'a b'" not in match else TorchrlFLError,
                       match=match):
        Propositions(names, **kwargs)


@pytest.mark.parametrize(
    "pattern, error, match",
    [
        (".* f<alien>", UnknownPropositionError, "Unknown proposition 'alien' at position 5"),
        (".* (f l)<x>", RegexSyntaxError, "no guard after '\\)'"),
        (".* f*<x>", RegexSyntaxError, "no guard after a repetition"),
        (".* f<~x>", RegexSyntaxError, "negates with '!'"),
        (".* f<>", RegexSyntaxError, "empty '<>'"),
        (".* f<x", RegexSyntaxError, "close the guard"),
        (".* f<x y>", RegexSyntaxError, "'&', '\\|' or '>'"),
    ],
)
def test_bad_guards_are_clear_errors(pattern, error, match):
    with pytest.raises(error, match=match):
        compile_guarded(pattern, ["n", "f", "l"], Propositions(["x", "y"]))


def test_a_guard_without_propositions_says_how_to_declare_them():
    with pytest.raises(RegexSyntaxError, match="needs declared propositions"):
        compile_regex(".* f<x>", ["n", "f"])


def test_labels_that_break_the_declarations_are_refused():
    ldfa = compile_guarded(".* f<a>", ["f"], Propositions(["a", "b"], exclusive=[["a", "b"]]))
    assert ldfa.label_index({"a"}) == 1
    # b is not used, so {a, b} projects to a (possible), but the full label is checked
    # by the monitor; here an unknown name is an error
    with pytest.raises(UnknownPropositionError, match="'z'"):
        ldfa.label_index({"z"})


def test_labeled_dfa_pickles_and_validates():
    ldfa = compile_guarded(".* f<x>", ["n", "f"], Propositions(["x"]))
    assert pickle.loads(pickle.dumps(ldfa)) == ldfa
    with pytest.raises(TorchrlFLError, match="expected the step symbols"):
        LabeledDFA(dfa=compile_regex(".* f", ["n", "f"]), actions=("n", "f"),
                   propositions=Propositions(["x"]), used=("x",), minterms=((False,), (True,)))


# ------------------------------------------------------------ the safety game
def _brute_force_winning(table, losing):
    """States with a memoryless strategy (q, m) -> a that never reaches a losing state."""
    q_count, m_count, a_count = table.shape
    winning = set()
    for strategy in itertools.product(range(a_count), repeat=q_count * m_count):
        choice = np.array(strategy).reshape(q_count, m_count)
        for q0 in range(q_count):
            if q0 in winning:
                continue
            seen, stack, ok = {q0}, [q0], True
            while stack and ok:
                q = stack.pop()
                if losing[q]:
                    ok = False
                    break
                for m in range(m_count):
                    t = int(table[q, m, choice[q, m]])
                    if t not in seen:
                        seen.add(t)
                        stack.append(t)
            if ok:
                winning.add(q0)
    return winning


@pytest.mark.parametrize("seed", range(40))
def test_safety_game_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    q, m, a = int(rng.integers(1, 5)), int(rng.integers(1, 3)), int(rng.integers(1, 3))
    table = rng.integers(0, q, size=(q, m, a))
    losing = rng.random(q) < 0.3
    assert set(np.flatnonzero(winning_mask(table, losing)).tolist()) == _brute_force_winning(
        table, losing
    )


def test_lookahead_mask_assumes_the_worst_labels():
    # after "n under x", every step under x violates: so n under x is forbidden only
    # with lookahead, and "f" is always fine
    ldfa = compile_guarded(".* n<x> <x>", ["n", "f"], Propositions(["x"]))
    alphabet = ActionAlphabet(["n", "f"])
    one_step = ldfa.allowed_table(alphabet, lookahead=False)
    lookahead = ldfa.allowed_table(alphabet, lookahead=True)
    start = ldfa.start
    assert one_step[start].tolist() == [[True, True], [True, True]]
    assert lookahead[start].tolist() == [[True, True], [False, True]]
    # the state after n under x is losing: the labels may be x next, whatever we do
    after = ldfa.trace([("n", {"x"})])[-1]
    assert after not in ldfa.winning_states() and after not in ldfa.accepting
    # the DOT source draws it dashed, and the accepting states (also losing) as accepting only
    dot = ldfa.to_dot().splitlines()
    assert f"  {after} [style=dashed];" in dot and f"  {start} [style=dashed];" not in dot
    for violation in ldfa.accepting:
        assert f"  {violation} [shape=doublecircle];" in dot
        assert f"  {violation} [style=dashed];" not in dot


def test_edge_labels_name_actions_and_guards():
    ldfa = compile_guarded(".* f<x & !y>", ["n", "f"], Propositions(["x", "y"]))
    labels = ldfa.edge_labels()
    assert labels[(0, 1)] == "f<x & !y>"
    assert "n" in labels[(0, 0)] and "f<" in labels[(0, 0)]
    assert 'label="f<x & !y>"' in ldfa.to_dot()


def test_draw_dfa_puts_guard_labels_on_the_edges():
    from torchrl_fl.automata import draw_dfa

    ldfa = compile_guarded(".* f<!x>", ["n", "f"], Propositions(["x"]))
    texts = [t.get_text() for t in draw_dfa(ldfa).axes[0].texts]
    assert "f<!x>" in texts  # the edge into the violation: fire while x does not hold
    assert any("n, f<x>" in t for t in texts)  # the self-loop of the start state


def test_holds_checks_a_full_assignment_against_every_group():
    props = Propositions(["a", "b", "c"], exclusive=[["a", "b"]], one_of=[["b", "c"]])
    expected = {v: v[0] + v[1] <= 1 and v[1] + v[2] == 1
                for v in itertools.product((False, True), repeat=3)}
    assert {v: props.holds(list(v)) for v in expected} == expected
    with pytest.raises(PropositionError, match="expected 3 bools"):
        props.holds([True])


def _minimax_winning(ldfas, alphabet, horizon):
    """Whether every label sequence of ``k`` steps can be survived from a joint state (a
    tuple; ``root``: whatever that state is), by plain recursion over each DFA's table."""

    props = next(d for d in ldfas if isinstance(d, LabeledDFA)).propositions
    names = props.names
    full = [dict(zip(names, v, strict=True))
            for v in itertools.product((False, True), repeat=len(names)) if props.holds(list(v))]

    def step(d, q, action, values):
        symbol = alphabet.symbol_of(action)
        if isinstance(d, LabeledDFA):
            return int(d.dfa.transitions[q, d.step_index(symbol, values)])
        return d.step(q, symbol)

    @functools.cache
    def survives(joint, k, root=False):
        if not root and any(q in d.accepting for d, q in zip(ldfas, joint, strict=True)):
            return False
        if k == 0:
            return True
        return all(any(survives(tuple(step(d, q, a, v) for d, q in zip(ldfas, joint,
                                                                        strict=True)), k - 1)
                       for a in range(alphabet.num_actions))
                   for v in full)

    return survives


@pytest.mark.parametrize("seed", range(8))
def test_product_game_matches_a_plain_minimax(seed):
    _check_product_game(seed)


def test_product_games_checked_include_winning_and_losing_states():
    outcomes = [o for seed in range(8) for o in _check_product_game(seed)]
    assert 0.1 < sum(outcomes) / len(outcomes) < 0.9


def _check_product_game(seed):
    """product_game's winning joint states against the minimax; returns what each was."""
    from torchrl_fl.automata.labeled import product_game

    rng = random.Random(seed)
    props = Propositions(["p0", "p1"], exclusive=[["p0", "p1"]] if seed % 2 else [])
    dfas = []
    for _ in range(2):
        text, _ = _random_pattern(rng, ["p0", "p1"])
        dfas.append(compile_guarded(f".* ({text})", ACTIONS, props))
    if seed % 3 == 0:  # one action-only constraint in the product
        dfas[1] = compile_regex(".* a a", ACTIONS)
    alphabet = ActionAlphabet(list(ACTIONS))
    used, minterms, nexts, allowed = product_game(dfas, alphabet)
    sizes = [d.num_states for d in dfas]
    survives = _minimax_winning(dfas, alphabet, None)
    horizon = int(np.prod(sizes)) + 1  # the game's value settles within |J| steps
    outcomes = []
    for joint in itertools.product(*(range(s) for s in sizes)):
        j = joint[0] * sizes[1] + joint[1]
        # some action under every label keeps the run safe from here on
        can_continue = bool(allowed[j].any(-1).all())
        assert can_continue == survives(joint, horizon, root=True), (joint, j)
        outcomes.append(can_continue)
    return outcomes


def test_node2vec_walks_the_step_symbols_of_a_labeled_dfa():
    from torchrl_fl.automata.embedding import node2vec_embedding

    ldfa = presets.build_state_conditioned("si-no-dithering-unless-dodging", ["n", "l", "r", "f"])
    kwargs = dict(walk_length=10, walks_per_node=10, epochs=1, seed=3)
    emb = node2vec_embedding(ldfa, **kwargs)
    assert emb.shape == (ldfa.num_states, 3)
    assert np.array_equal(emb, node2vec_embedding(ldfa.dfa, **kwargs))
