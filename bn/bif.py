"""Read and write the BIF (Bayesian Interchange Format) used by the bnlearn network repository.

Supported input: ``network`` blocks, ``variable`` blocks with ``type discrete [ n ] { ... };``
and ``property`` lines, ``probability ( X | P1, P2 )`` blocks with rows ``(s1, s2) p, ...;``,
``table p, ...;`` and ``default p, ...;`` entries, ``//`` and ``/* */`` comments, and quoted
names. A ``table`` entry with parents lists the child-major table, the last parent varying
fastest (pgmpy's convention): ``P(x | p1..pk)`` at position ``x * prod|P| + flat(p1..pk)``.
``.gz`` files are decompressed. Malformed input raises BIFError naming the line and token.
"""

from __future__ import annotations

import gzip
import math
import os
import re
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from itertools import product
from pathlib import Path

import numpy as np

from .network import Network, NetworkError

__all__ = ["BIFError", "format_bif", "parse_bif", "read_bif", "write_bif"]


class BIFError(ValueError):
    """Malformed BIF input or a network that cannot be written as BIF."""


_PUNCT = frozenset("{}()[];,|")
_TOKEN_RE = re.compile(
    r'\s+|//[^\n]*|/\*.*?\*/|("[^"\n]*")'
    r'|([{}()\[\];,|]|(?:[^\s{}()\[\];,|"/]|/(?![/*]))[^\s{}()\[\];,|"/]*'
    r'(?:/(?![/*])[^\s{}()\[\];,|"/]*)*|.)',
    re.DOTALL,
)
# Group 1: a quoted name (quotes kept); group 2: punctuation, a word, or one stray character
# ('"' of an unterminated name, '/' of an unterminated comment). Whitespace and comments match
# with both groups empty and are dropped.


_SIMPLE_TOKEN_RE = re.compile(r"[^\s{}()\[\];,|]+|[{}()\[\];,|]")
"""Same tokens as _TOKEN_RE for text without quotes and slashes (the usual bnlearn file)."""


def _tokenize(text: str) -> list[str]:
    if '"' not in text and "/" not in text:
        return _SIMPLE_TOKEN_RE.findall(text)
    return [q or o for q, o in _TOKEN_RE.findall(text) if q or o]


def _token_line(text: str, index: int) -> int:
    """Line number (1-based) of token ``index``, by re-scanning (only used for errors)."""
    n = -1
    for m in _TOKEN_RE.finditer(text):
        if m.group(1) or m.group(2):
            n += 1
            if n == index:
                return text.count("\n", 0, m.start()) + 1
    return text.count("\n") + 1


def _is_word(tok: str) -> bool:
    return tok[0] == '"' or tok not in _PUNCT


def _unquote(tok: str) -> str:
    return tok[1:-1] if tok[0] == '"' else tok


class _Parser:
    def __init__(self, text: str, source: str):
        self.text = text
        self.toks = _tokenize(text)
        self.i = 0
        self.source = source
        for stray, what in (('"', "unterminated quoted name"), ("/", "unterminated /* comment")):
            if stray in text and stray in self.toks:
                raise self.error(what, self.toks.index(stray), show=False)

    def line(self, index: int) -> int:
        return _token_line(self.text, index)

    def error(self, msg: str, index: int | None = None, show: bool = True) -> BIFError:
        index = self.i if index is None else index
        if index >= len(self.toks):
            last = self.line(len(self.toks) - 1) if self.toks else 1
            return BIFError(f"{self.source}:{last}: {msg}, got end of file")
        got = f", got {self.toks[index]!r}" if show else ""
        return BIFError(f"{self.source}:{self.line(index)}: {msg}{got}")

    def peek(self) -> str | None:
        return self.toks[self.i] if self.i < len(self.toks) else None

    def expect(self, text: str) -> int:
        if self.peek() != text:
            raise self.error(f"expected {text!r}")
        self.i += 1
        return self.i - 1

    def accept(self, text: str) -> bool:
        if self.peek() == text:
            self.i += 1
            return True
        return False

    def name(self, what: str) -> int:
        """Consume a name token; return its index (read it with ``self.text_of``)."""
        tok = self.peek()
        if tok is None or not _is_word(tok):
            raise self.error(f"expected {what}")
        self.i += 1
        return self.i - 1

    def text_of(self, index: int) -> str:
        return _unquote(self.toks[index])

    def skip_property(self) -> None:
        start = self.expect("property")
        while True:
            tok = self.peek()
            if tok is None:
                raise self.error(f"unterminated property (line {self.line(start)}), expected ';'")
            self.i += 1
            if tok == ";":
                return

    def numbers(self) -> tuple[list[float], int]:
        """Consume ``p, p, ... ;``; return the values and the index of the first number."""
        first = self.i
        toks = self.toks
        try:
            end = toks.index(";", first)
        except ValueError:
            end = len(toks)
        chunk = [t for t in toks[first:end] if t != ","]
        try:
            arr = np.array(chunk, dtype=np.str_).astype(np.float64)
            ok = bool(np.isfinite(arr).all())
        except ValueError:
            ok = False
        if not ok:
            arr = []
            for j in range(first, end):
                tok = toks[j]
                if tok == ",":
                    continue
                try:
                    val = float(tok) if tok[0] != '"' else math.nan
                except ValueError:
                    val = math.nan
                if not math.isfinite(val):
                    raise self.error("expected a probability (a finite number)", j)
                arr.append(val)
        vals = arr.tolist() if isinstance(arr, np.ndarray) else arr
        self.i = end
        self.expect(";")
        return vals, first


@dataclass
class _ProbBlock:
    var: int  # token index of the variable name
    parents: list[int]
    table: tuple[list[float], int] | None
    default: tuple[list[float], int] | None
    rows: list[tuple[list[int], list[float], int]]  # (label token indices, values, "(" index)


def parse_bif(text: str, source: str = "<string>") -> Network:
    """Parse BIF text into a validated Network; ``source`` prefixes error messages."""
    p = _Parser(text, source)
    name = "unknown"
    states: dict[str, tuple[str, ...]] = {}
    decl: dict[str, int] = {}
    blocks: dict[str, _ProbBlock] = {}
    while p.peek() is not None:
        kw = p.peek()
        if kw == "network":
            p.i += 1
            if not p.accept("{"):
                name = p.text_of(p.name("a network name"))
                p.expect("{")
            while not p.accept("}"):
                if p.peek() == "property":
                    p.skip_property()
                else:
                    raise p.error("expected 'property' or '}' in the network block")
        elif kw == "variable":
            p.i += 1
            vi = p.name("a variable name")
            var = p.text_of(vi)
            if var in states:
                raise p.error(f"variable {var!r} declared twice (first on line "
                              f"{p.line(decl[var])})", vi, show=False)
            p.expect("{")
            sts = None
            while not p.accept("}"):
                tok = p.peek()
                if tok == "property":
                    p.skip_property()
                elif tok == "type":
                    if sts is not None:
                        raise p.error(f"variable {var!r} has a second type")
                    sts = _variable_type(p, var)
                else:
                    raise p.error(f"expected 'type', 'property' or '}}' in variable {var!r}")
            if sts is None:
                raise p.error(f"variable {var!r} has no 'type discrete' declaration", vi,
                              show=False)
            states[var] = sts
            decl[var] = vi
        elif kw == "probability":
            p.i += 1
            blk = _probability_block(p)
            var = p.text_of(blk.var)
            if var in blocks:
                raise p.error(f"second probability block for {var!r} (first on line "
                              f"{p.line(blocks[var].var)})", blk.var, show=False)
            blocks[var] = blk
        else:
            raise p.error("expected 'network', 'variable' or 'probability'")

    if not states:
        raise BIFError(f"{source}: no variables declared")
    parents: dict[str, tuple[str, ...]] = {}
    cpts: dict[str, np.ndarray] = {}
    for var, blk in blocks.items():
        if var not in states:
            raise p.error("probability block for an undeclared variable", blk.var)
        for pi in blk.parents:
            if p.text_of(pi) not in states:
                raise p.error(f"probability block of {var!r} names an undeclared parent", pi)
        parents[var] = tuple(p.text_of(pi) for pi in blk.parents)
        cpts[var] = _cpt_from_block(p, var, blk, states)
    for var in states:
        if var not in blocks:
            raise p.error(f"variable {var!r} has no probability block", decl[var], show=False)
    try:
        return Network(states, parents, cpts, name)
    except NetworkError as e:
        where = source
        if e.variable in blocks:
            where = f"{source}:{p.line(blocks[e.variable].var)}"
        raise BIFError(f"{where}: {e}") from None


def _variable_type(p: _Parser, var: str) -> tuple[str, ...]:
    p.expect("type")
    p.expect("discrete")
    p.expect("[")
    ni = p.name("the number of states")
    try:
        n = int(p.toks[ni])
    except ValueError:
        raise p.error("expected the number of states", ni) from None
    if n < 1:
        raise p.error("expected a positive number of states", ni)
    p.expect("]")
    p.expect("{")
    sts: list[int] = []
    while not p.accept("}"):
        if sts and p.accept(","):
            continue
        sts.append(p.name(f"a state name of {var!r}"))
    p.expect(";")
    if len(sts) != n:
        raise p.error(f"variable {var!r} declares {n} states but lists {len(sts)}", ni,
                      show=False)
    seen: set[str] = set()
    for si in sts:
        if p.text_of(si) in seen:
            raise p.error(f"variable {var!r} has a duplicate state name", si)
        seen.add(p.text_of(si))
    return tuple(p.text_of(si) for si in sts)


def _probability_block(p: _Parser) -> _ProbBlock:
    p.expect("(")
    vi = p.name("a variable name")
    var = p.text_of(vi)
    parents: list[int] = []
    bar = p.accept("|")  # without '|': old style "probability ( X P1 P2 )"
    while not p.accept(")"):
        if parents and p.accept(","):
            continue
        parents.append(p.name("a parent name" if bar else "a parent name or ')'"))
    if bar and not parents:
        raise p.error(f"'|' without parents in the probability block of {var!r}", vi,
                      show=False)
    seen = {var}
    for pi in parents:
        if p.text_of(pi) in seen:
            raise p.error(f"probability block of {var!r} repeats a variable", pi)
        seen.add(p.text_of(pi))
    p.expect("{")
    blk = _ProbBlock(vi, parents, None, None, [])
    while not p.accept("}"):
        tok = p.peek()
        if tok is None:
            raise p.error(f"unterminated probability block of {var!r}")
        if tok == "property":
            p.skip_property()
        elif tok in ("table", "default"):
            if getattr(blk, tok) is not None:
                raise p.error(f"second '{tok}' entry for {var!r}")
            p.i += 1
            setattr(blk, tok, p.numbers())
        elif tok == "(":
            open_i = p.i
            p.i += 1
            label: list[int] = []
            while not p.accept(")"):
                if label and p.accept(","):
                    continue
                label.append(p.name("a parent state name"))
            vals, _ = p.numbers()
            blk.rows.append((label, vals, open_i))
        else:
            raise p.error(f"expected '(', 'table', 'default', 'property' or '}}' in the "
                          f"probability block of {var!r}")
    return blk


def _cpt_from_block(p: _Parser, var: str, blk: _ProbBlock, states) -> np.ndarray:
    card = len(states[var])
    pas = [p.text_of(pi) for pi in blk.parents]
    pcards = [len(states[x]) for x in pas]
    ncols = math.prod(pcards)
    if blk.table is not None:
        if blk.rows or blk.default is not None:
            raise p.error(f"probability block of {var!r} mixes 'table' with rows or "
                          "'default'", blk.var, show=False)
        vals, first = blk.table
        if len(vals) != card * ncols:
            raise p.error(f"'table' of {var!r} needs {card * ncols} numbers ({card} states x "
                          f"{ncols} parent combinations), found {len(vals)}", first, show=False)
        arr = np.array(vals).reshape(card, *pcards)
        return np.moveaxis(arr, 0, -1)
    cpt = np.full((*pcards, card), np.nan)
    for label, vals, open_i in blk.rows:
        if len(label) != len(pas):
            raise p.error(f"row of {var!r} names {len(label)} parent states, expected "
                          f"{len(pas)} ({', '.join(pas)})", open_i, show=False)
        idx = []
        for pname, si in zip(pas, label, strict=True):
            st = p.text_of(si)
            if st not in states[pname]:
                raise p.error(f"unknown state of parent {pname!r} (states "
                              f"{', '.join(states[pname])})", si)
            idx.append(states[pname].index(st))
        if len(vals) != card:
            raise p.error(f"row of {var!r} needs {card} numbers, found {len(vals)}", open_i,
                          show=False)
        if not np.isnan(cpt[tuple(idx)]).all():
            raise p.error(f"row for parent states ({', '.join(p.text_of(i) for i in label)}) "
                          f"of {var!r} given twice", open_i, show=False)
        cpt[tuple(idx)] = vals
    if blk.default is not None:
        vals, first = blk.default
        if len(vals) != card:
            raise p.error(f"'default' of {var!r} needs {card} numbers, found {len(vals)}",
                          first, show=False)
        missing = np.isnan(cpt[..., 0])
        cpt[missing] = vals
    missing = np.argwhere(np.isnan(cpt[..., 0]))
    if len(missing):
        first_missing = ", ".join(states[x][i] for x, i in zip(pas, missing[0], strict=True))
        raise p.error(f"probability block of {var!r} has no row for parent states "
                      f"({first_missing}) and no 'default'", blk.var, show=False)
    return cpt


def read_bif(path: str | os.PathLike) -> Network:
    """Read a BIF file (``.gz`` compressed or plain text) into a validated Network."""
    path = Path(path)
    raw = path.read_bytes()
    if raw[:2] == b"\x1f\x8b":
        raw = gzip.decompress(raw)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise BIFError(f"{path}: not UTF-8 text ({e})") from None
    return parse_bif(text, str(path))


_PLAIN = re.compile(r"[A-Za-z0-9_.+\-]+")
_KEYWORDS = {"network", "variable", "probability", "property", "type", "discrete", "table",
             "default"}


def _bif_name(kind: str, name: str) -> str:
    if _PLAIN.fullmatch(name) and name not in _KEYWORDS:
        return name
    if '"' in name or "\n" in name or "\r" in name:
        raise BIFError(f"{kind} {name!r} cannot be written as BIF (contains a quote or newline)")
    return f'"{name}"'


def _fmt(x: float) -> str:
    return repr(float(x))


def _lines(net: Network) -> Iterator[str]:
    yield f"network {_bif_name('network name', net.name)} {{"
    yield "}"
    for v in net.variables:
        sts = ", ".join(_bif_name(f"state of {v!r}", s) for s in net.states[v])
        yield f"variable {_bif_name('variable', v)} {{"
        yield f"  type discrete [ {len(net.states[v])} ] {{ {sts} }};"
        yield "}"
    for v in net.variables:
        pas = net.parents[v]
        cpt = net.cpts[v]
        head = _bif_name("variable", v)
        if pas:
            head += " | " + ", ".join(_bif_name("variable", x) for x in pas)
        yield f"probability ( {head} ) {{"
        if not pas:
            yield "  table " + ", ".join(_fmt(x) for x in cpt) + ";"
        else:
            for idx in product(*(range(net.cardinality(x)) for x in pas)):
                label = ", ".join(_bif_name(f"state of {x!r}", net.states[x][i])
                                  for x, i in zip(pas, idx, strict=True))
                yield f"  ({label}) " + ", ".join(_fmt(x) for x in cpt[idx]) + ";"
        yield "}"


def format_bif(net: Network) -> str:
    """BIF text for ``net``; floats are written with ``repr`` so reading back is exact."""
    return "\n".join(_lines(net)) + "\n"


def write_bif(net: Network, path: str | os.PathLike) -> None:
    """Write ``net`` as BIF to ``path`` atomically (temporary file, then ``os.replace``)."""
    if not isinstance(net, Network):
        raise TypeError(f"expected a bn.Network, got {type(net).__name__}")
    text = format_bif(net)
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
