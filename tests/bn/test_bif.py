"""BIF reading and writing: round trips, the dialects bnlearn uses, errors with line and token."""

import gzip
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import bn
from tests.bn.helpers import random_network

SMALL = """\
// a comment
network "tiny net" {
  property author = someone ;
}
variable A {
  type discrete [ 2 ] { a0, a1 };
  property position = (1, 2) ;
}
variable "B var" {
  type discrete [ 3 ] { b0, "b 1", b2 };
}
/* block
   comment */
probability ( A ) {
  table 0.25, 0.75;
}
probability ( "B var" | A ) {
  (a1) 0.1, 0.2, 0.7;
  default 0.5 0.5 0.0;
}
"""


def test_parse_dialect_features():
    net = bn.parse_bif(SMALL)
    assert net.name == "tiny net"
    assert net.states == {"A": ("a0", "a1"), "B var": ("b0", "b 1", "b2")}
    assert net.parents["B var"] == ("A",)
    np.testing.assert_array_equal(net.cpts["A"], [0.25, 0.75])
    # default fills the rows that are not listed
    np.testing.assert_array_equal(net.cpts["B var"], [[0.5, 0.5, 0.0], [0.1, 0.2, 0.7]])


def test_table_with_parents_is_child_major_last_parent_fastest():
    text = """
    variable X { type discrete [ 2 ] { x0, x1 }; }
    variable P { type discrete [ 2 ] { p0, p1 }; }
    variable Q { type discrete [ 3 ] { q0, q1, q2 }; }
    probability ( P ) { table 0.5, 0.5; }
    probability ( Q ) { table 0.2, 0.3, 0.5; }
    probability ( X | P, Q ) { table 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4; }
    """
    net = bn.parse_bif(text)
    # P(X=x0 | P, Q) are the first six numbers, Q varying fastest
    np.testing.assert_allclose(net.cpts["X"][..., 0], [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    np.testing.assert_allclose(net.cpts["X"][..., 1], [[0.9, 0.8, 0.7], [0.6, 0.5, 0.4]])


def test_old_style_header_without_bar():
    text = """variable A { type discrete [ 2 ] { t, f }; }
    variable B { type discrete [ 2 ] { t, f }; }
    probability ( A ) { table 0.5, 0.5; }
    probability ( B A ) { (t) 0.9, 0.1; (f) 0.2, 0.8; }"""
    net = bn.parse_bif(text)
    assert net.parents["B"] == ("A",)
    np.testing.assert_allclose(net.cpts["B"], [[0.9, 0.1], [0.2, 0.8]])


def test_rows_may_come_in_any_order_and_name_states():
    text = """variable A { type discrete [ 2 ] { lo, hi }; }
    variable B { type discrete [ 2 ] { no, yes }; }
    probability ( A ) { table 0.5, 0.5; }
    probability ( B | A ) { (hi) 0.3, 0.7; (lo) 0.6, 0.4; }"""
    net = bn.parse_bif(text)
    np.testing.assert_allclose(net.cpts["B"], [[0.6, 0.4], [0.3, 0.7]])


GOOD_HEAD = "variable A { type discrete [ 2 ] { a0, a1 }; }\n"

BAD = [
    ("variable A { type discrete [ 2 ] { a0, a1 } }\n", 1, r"expected ';', got '}'"),
    ("variable A {\n  type discrete [ two ] { a0, a1 };\n}\n", 2,
     r"expected the number of states, got 'two'"),
    ("variable A {\n  type discrete [ 3 ] { a0, a1 };\n}\n", 2,
     r"'A' declares 3 states but lists 2"),
    ("variable A {\n type discrete [ 2 ] { a0, a0 };\n}\n", 2,
     r"'A' has a duplicate state name, got 'a0'"),
    ("variable A { type continuous [ 2 ] { a0, a1 }; }\n", 1, r"expected 'discrete', got "
     r"'continuous'"),
    ("varible A { }\n", 1, r"expected 'network', 'variable' or 'probability', got 'varible'"),
    (GOOD_HEAD + "probability ( A ) {\n  table 0.5, 0.5x;\n}\n", 3,
     r"expected a probability \(a finite number\), got '0\.5x'"),
    (GOOD_HEAD + "probability ( A ) {\n  table 0.5, nan;\n}\n", 3,
     r"expected a probability \(a finite number\), got 'nan'"),
    (GOOD_HEAD + "probability ( A ) {\n  table 0.5;\n}\n", 3,
     r"'table' of 'A' needs 2 numbers \(2 states x 1 parent combinations\), found 1"),
    (GOOD_HEAD + "probability ( A ) {\n  table 0.5, 0.6;\n}\n", 2,
     r"'A'.*column P\(A\).*sums to 1\.1"),
    (GOOD_HEAD + "probability ( A ) {\n  table 0.5, 0.5;\n}\nprobability ( A ) {\n"
     "  table 0.5, 0.5;\n}\n", 5, r"second probability block for 'A' \(first on line 2\)"),
    (GOOD_HEAD + "probability ( Z ) {\n  table 1.0;\n}\n", 2,
     r"probability block for an undeclared variable, got 'Z'"),
    (GOOD_HEAD + "probability ( A | Z ) {\n  table 0.5, 0.5;\n}\n", 2,
     r"names an undeclared parent, got 'Z'"),
    (GOOD_HEAD + "variable B { type discrete [ 2 ] { b0, b1 }; }\n"
     "probability ( A ) { table 0.5, 0.5; }\nprobability ( B | A ) {\n  (a0) 0.5, 0.5;\n"
     "  (a2) 0.5, 0.5;\n}\n", 6, r"unknown state of parent 'A' \(states a0, a1\), got 'a2'"),
    (GOOD_HEAD + "variable B { type discrete [ 2 ] { b0, b1 }; }\n"
     "probability ( A ) { table 0.5, 0.5; }\nprobability ( B | A ) {\n  (a0) 0.5, 0.5;\n}\n",
     4, r"'B' has no row for parent states \(a1\) and no 'default'"),
    (GOOD_HEAD + "variable B { type discrete [ 2 ] { b0, b1 }; }\n"
     "probability ( A ) { table 0.5, 0.5; }\nprobability ( B | A ) {\n  (a0) 0.5, 0.5;\n"
     "  (a0) 0.5, 0.5;\n  (a1) 0.5, 0.5;\n}\n", 6, r"row for parent states \(a0\) of 'B' given "
     r"twice"),
    (GOOD_HEAD + "variable B { type discrete [ 2 ] { b0, b1 }; }\n"
     "probability ( A ) { table 0.5, 0.5; }\nprobability ( B | A ) {\n  (a0) 0.5, 0.5, 0.0;\n"
     "}\n", 5, r"row of 'B' needs 2 numbers, found 3"),
    (GOOD_HEAD + "variable B { type discrete [ 2 ] { b0, b1 }; }\nprobability ( B ) { table "
     "0.5, 0.5; }\n", 1, r"variable 'A' has no probability block"),
    (GOOD_HEAD + "variable B { type discrete [ 2 ] { b0, b1 }; }\n"
     "probability ( A | B ) { (b0) 0.5, 0.5; (b1) 0.5, 0.5; }\n"
     "probability ( B | A ) { (a0) 0.5, 0.5; (a1) 0.5, 0.5; }\n", 3, r"cycle"),
    (GOOD_HEAD + "probability ( A ) {\n  table 0.5, 0.5;\n", 3,
     r"unterminated probability block of 'A', got end of file"),
    (GOOD_HEAD + "probability ( A ) { table 0.5, 0.5; }\n/* open comment\n", 3,
     r"unterminated /\* comment"),
    ('variable "A { type discrete [ 1 ] { a }; }\n', 1, r"unterminated quoted name"),
    ("", None, r"no variables declared"),
]


@pytest.mark.parametrize("text, line, match", BAD)
def test_malformed_input_names_line_and_token(text, line, match):
    with pytest.raises(bn.BIFError, match=match) as info:
        bn.parse_bif(text, source="net.bif")
    msg = str(info.value)
    if line is not None:
        assert msg.startswith(f"net.bif:{line}: "), msg
    else:
        assert msg.startswith("net.bif"), msg


def test_read_gz_and_plain_files(tmp_path):
    net = bn.parse_bif(SMALL)
    plain = tmp_path / "tiny.bif"
    bn.write_bif(net, plain)
    gz = tmp_path / "tiny.bif.gz"
    gz.write_bytes(gzip.compress(plain.read_bytes()))
    assert bn.read_bif(plain) == net
    assert bn.read_bif(gz) == net
    (tmp_path / "bad.bif").write_bytes(b"\xff\xfe variable")
    with pytest.raises(bn.BIFError, match="not UTF-8"):
        bn.read_bif(tmp_path / "bad.bif")


def test_write_is_atomic_and_leaves_no_temporary_files(tmp_path):
    target = tmp_path / "net.bif"
    target.write_text("old contents")
    bad = bn.Network({'say "hi"': ("a",)}, {}, {'say "hi"': [1.0]})
    with pytest.raises(bn.BIFError, match=r"cannot be written as BIF"):
        bn.write_bif(bad, target)
    assert target.read_text() == "old contents"  # untouched
    net = bn.parse_bif(SMALL)
    bn.write_bif(net, target)
    assert bn.read_bif(target) == net
    assert os.listdir(tmp_path) == ["net.bif"]


def test_round_trip_of_the_accident_network(tmp_path):
    net = bn.accident.load_accident_network()
    bn.write_bif(net, tmp_path / "a.bif")
    back = bn.read_bif(tmp_path / "a.bif")
    assert back == net  # same name, order, states, parents and bit-identical CPTs
    assert bn.format_bif(back) == bn.format_bif(net)


NAMES = st.text(alphabet=st.sampled_from("abAB01_-.+ |(){};,/*é"), min_size=1, max_size=6).map(
    str.strip).filter(bool)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 6), data=st.data())
def test_write_then_read_gives_the_same_network(seed, n, data):
    base = random_network(seed, n, zero_fraction=0.2)
    names = data.draw(st.lists(NAMES, min_size=n, max_size=n, unique=True), label="names")
    rename = dict(zip(base.variables, names, strict=True))
    states = {}
    for v in base.variables:
        card = base.cardinality(v)
        states[rename[v]] = tuple(data.draw(st.lists(NAMES, min_size=card, max_size=card,
                                                     unique=True), label=f"states of {v}"))
    net = bn.Network(states, {rename[v]: tuple(rename[p] for p in base.parents[v])
                              for v in base.variables},
                     {rename[v]: base.cpts[v] for v in base.variables},
                     name=data.draw(NAMES, label="net name"))
    back = bn.parse_bif(bn.format_bif(net))
    assert back == net
