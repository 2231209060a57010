"""Discrete Bayesian network: named variables and states, parents, conditional probability tables.

A conditional probability table (CPT) of a variable ``X`` with parents ``(P1, ..., Pk)`` is a
float64 array of shape ``(|P1|, ..., |Pk|, |X|)``: ``cpt[p1, ..., pk, x] = P(X=x | P1=p1, ...)``.
The child is the *last* axis; every "column" ``cpt[p1, ..., pk, :]`` sums to 1.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

__all__ = ["Network", "NetworkError", "SUM_TOLERANCE"]

SUM_TOLERANCE = 1e-6
"""Largest accepted ``|sum - 1|`` of a CPT column."""


class NetworkError(ValueError):
    """Invalid network definition; ``variable`` names the offending variable (or None)."""

    def __init__(self, message: str, variable: str | None = None):
        super().__init__(message)
        self.variable = variable


def _check_name(kind: str, name: object) -> str:
    if not isinstance(name, str) or not name or name != name.strip():
        raise NetworkError(f"{kind} name must be a non-empty string without surrounding "
                           f"whitespace, got {name!r}")
    return str(name)  # plain str, also for str subclasses such as numpy.str_


@dataclass(frozen=True, eq=False, repr=False)
class Network:
    """Validated, immutable discrete Bayesian network.

    Args:
      states: variable name -> sequence of state names (declaration order is kept).
      parents: variable name -> sequence of parent names; a missing entry means no parents.
      cpts: variable name -> array-like of shape ``(*parent cardinalities, own cardinality)``
        (child last) holding ``P(variable | parents)``; converted to read-only float64.
      name: network name (used by BIF output).

    Raises:
      NetworkError (a ValueError) naming the variable for: unknown variable or parent, cycle,
      duplicate state names, missing CPT, wrong CPT shape, negative or non-finite entry, or a
      column whose sum differs from 1 by more than ``SUM_TOLERANCE``.
    """

    states: Mapping[str, tuple[str, ...]]
    parents: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    cpts: Mapping[str, np.ndarray] = field(default_factory=dict)
    name: str = "unknown"

    def __post_init__(self):
        if not isinstance(self.states, Mapping) or not self.states:
            raise NetworkError(f"states must be a non-empty mapping, got {self.states!r}")
        states: dict[str, tuple[str, ...]] = {}
        for var, sts in self.states.items():
            var = _check_name("variable", var)
            if isinstance(sts, str) or not isinstance(sts, Iterable):
                raise NetworkError(f"variable {var!r}: states must be a sequence of names, "
                                   f"got {sts!r}", var)
            sts = tuple(str(s) if isinstance(s, str) else s for s in sts)
            if len(sts) < 1:
                raise NetworkError(f"variable {var!r} has no states", var)
            for s in sts:
                try:
                    _check_name("state", s)
                except NetworkError as e:
                    raise NetworkError(f"variable {var!r}: {e}", var) from None
            seen: set[str] = set()
            for s in sts:
                if s in seen:
                    raise NetworkError(f"variable {var!r} has duplicate state name {s!r}", var)
                seen.add(s)
            states[var] = sts

        if not isinstance(self.parents, Mapping):
            raise NetworkError(f"parents must be a mapping, got {self.parents!r}")
        parents: dict[str, tuple[str, ...]] = {v: () for v in states}
        for var, pas in self.parents.items():
            if var not in states:
                raise NetworkError(f"parents given for unknown variable {var!r}", var)
            if isinstance(pas, str) or not isinstance(pas, Iterable):
                raise NetworkError(f"variable {var!r}: parents must be a sequence of names, "
                                   f"got {pas!r}", var)
            pas = tuple(pas)
            for p in pas:
                if p not in states:
                    raise NetworkError(f"variable {var!r} has unknown parent {p!r}", var)
                if p == var:
                    raise NetworkError(f"variable {var!r} is its own parent (cycle)", var)
            if len(set(pas)) != len(pas):
                raise NetworkError(f"variable {var!r} lists a parent twice: {pas!r}", var)
            parents[var] = pas

        order = _topological_order(states, parents)

        if not isinstance(self.cpts, Mapping):
            raise NetworkError(f"cpts must be a mapping, got {self.cpts!r}")
        for var in self.cpts:
            if var not in states:
                raise NetworkError(f"CPT given for unknown variable {var!r}", var)
        cpts: dict[str, np.ndarray] = {}
        for var in states:
            if var not in self.cpts:
                raise NetworkError(f"variable {var!r} has no CPT", var)
            cpts[var] = _check_cpt(var, self.cpts[var], states, parents[var])

        object.__setattr__(self, "states", MappingProxyType(states))
        object.__setattr__(self, "parents", MappingProxyType(parents))
        object.__setattr__(self, "cpts", MappingProxyType(cpts))
        if not isinstance(self.name, str) or not self.name:
            raise NetworkError(f"network name must be a non-empty string, got {self.name!r}")
        object.__setattr__(self, "_order", order)
        object.__setattr__(self, "_index", {v: i for i, v in enumerate(states)})
        object.__setattr__(self, "_cache", {})
        digest = hashlib.sha256(repr((self.name, states, parents)).encode())
        for var in states:
            digest.update(cpts[var].tobytes())
        object.__setattr__(self, "_digest", digest.hexdigest())

    # ----------------------------------------------------------------------------- queries
    @property
    def variables(self) -> tuple[str, ...]:
        """Variable names in declaration order."""
        return tuple(self.states)

    @property
    def topological_order(self) -> tuple[str, ...]:
        """Variable names, every parent before its children."""
        return self._order

    def cardinality(self, var: str) -> int:
        """Number of states of ``var``."""
        return len(self.states[self.check_variable(var)])

    def check_variable(self, var: object, role: str = "variable") -> str:
        """Return ``var`` if it is a variable of the network, else raise NetworkError."""
        if not isinstance(var, str) or var not in self._index:
            raise NetworkError(f"unknown {role} {var!r}; the network has "
                               f"{_preview(self.variables)}", var if isinstance(var, str) else None)
        return var

    def state_index(self, var: str, state: str) -> int:
        """Index of the state named ``state`` of ``var``."""
        sts = self.states[self.check_variable(var)]
        try:
            return sts.index(state)
        except ValueError:
            raise NetworkError(f"variable {var!r} has no state {state!r}; states are {sts}",
                               var) from None

    def ancestors(self, variables: Iterable[str]) -> frozenset[str]:
        """The given variables together with all their ancestors."""
        todo = [self.check_variable(v) for v in variables]
        out: set[str] = set()
        while todo:
            v = todo.pop()
            if v not in out:
                out.add(v)
                todo.extend(self.parents[v])
        return frozenset(out)

    def children(self, var: str) -> tuple[str, ...]:
        """Variables that have ``var`` as a parent, in declaration order."""
        self.check_variable(var)
        return tuple(v for v in self.states if var in self.parents[v])

    def replace_cpt(self, var: str, cpt) -> Network:
        """A copy of the network with the CPT of ``var`` replaced (validated)."""
        self.check_variable(var)
        cpts = dict(self.cpts)
        cpts[var] = cpt
        return Network(dict(self.states), dict(self.parents), cpts, self.name)

    def __getstate__(self) -> dict:
        # the cache holds compiled functions and device arrays: not pickled, rebuilt on demand
        state = dict(self.__dict__)
        state["_cache"] = {}
        for k in ("states", "parents", "cpts"):
            state[k] = dict(state[k])
        return state

    def __setstate__(self, state: dict) -> None:
        for k in ("states", "parents", "cpts"):
            state[k] = MappingProxyType(state[k])
        self.__dict__.update(state)

    # ------------------------------------------------------------------------ comparisons
    def equals(self, other: object, atol: float = 0.0) -> bool:
        """Same variables, states, parents and CPTs (within ``atol``); name and order ignored.

        ``==`` is stricter: it also compares the name and the declaration order, exactly.
        """
        if not isinstance(other, Network):
            return False
        if dict(self.states) != dict(other.states):
            return False
        if dict(self.parents) != dict(other.parents):
            return False
        return all(np.allclose(self.cpts[v], other.cpts[v], rtol=0.0, atol=atol)
                   for v in self.states)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Network):
            return NotImplemented
        return self._digest == other._digest

    def __hash__(self) -> int:
        return hash(self._digest)

    def __repr__(self) -> str:
        n_edges = sum(len(p) for p in self.parents.values())
        return (f"Network(name={self.name!r}, {len(self.states)} variables, {n_edges} edges: "
                f"{_preview(self.variables)})")


def _preview(names: Sequence[str], n: int = 8) -> str:
    names = list(names)
    head = ", ".join(repr(v) for v in names[:n])
    return f"[{head}{', ...' if len(names) > n else ''}]"


def _topological_order(states: Mapping[str, tuple], parents: Mapping[str, tuple]) -> tuple:
    order: list[str] = []
    mark: dict[str, int] = {}  # 1 = on the stack, 2 = done
    for root in states:
        if mark.get(root) == 2:
            continue
        stack = [(root, iter(parents[root]))]
        mark[root] = 1
        path = [root]
        while stack:
            v, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                stack.pop()
                path.pop()
                mark[v] = 2
                order.append(v)
            elif mark.get(nxt) == 1:
                cyc = path[path.index(nxt):] + [nxt]
                raise NetworkError(f"cycle through variable {nxt!r}: "
                                   + " <- ".join(repr(c) for c in cyc), nxt)
            elif mark.get(nxt) is None:
                mark[nxt] = 1
                path.append(nxt)
                stack.append((nxt, iter(parents[nxt])))
    return tuple(order)


def _check_cpt(var: str, cpt, states: Mapping[str, tuple], pas: tuple[str, ...]) -> np.ndarray:
    want = tuple(len(states[p]) for p in pas) + (len(states[var]),)
    try:
        arr = np.array(cpt, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise NetworkError(f"variable {var!r}: CPT is not a numeric array ({e})", var) from None
    if arr.shape != want:
        dims = ", ".join(f"{p}={len(states[p])}" for p in (*pas, var))
        raise NetworkError(f"variable {var!r}: CPT has shape {arr.shape}, expected {want} "
                           f"(parents first, the variable last: {dims})", var)
    bad = ~np.isfinite(arr)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise NetworkError(f"variable {var!r}: CPT entry {_describe(where, var, states, pas)} "
                           f"is {float(arr[where])!r}, not finite", var)
    if (arr < 0).any():
        where = tuple(int(i) for i in np.argwhere(arr < 0)[0])
        raise NetworkError(f"variable {var!r}: CPT entry {_describe(where, var, states, pas)} "
                           f"is negative ({float(arr[where])!r})", var)
    sums = arr.sum(axis=-1)
    off = np.abs(sums - 1.0) > SUM_TOLERANCE
    if off.any():
        col = tuple(int(i) for i in np.argwhere(off)[0]) if sums.ndim else ()
        given = ", ".join(f"{p}={states[p][c]}" for p, c in zip(pas, col, strict=True))
        label = f"P({var} | {given})" if pas else f"P({var})"
        raise NetworkError(f"variable {var!r}: CPT column {label} (index {col}) sums to "
                           f"{float(sums[col]):.10g}, not 1 (tolerance {SUM_TOLERANCE:g})", var)
    arr.setflags(write=False)
    return arr


def _describe(where: tuple[int, ...], var: str, states: Mapping, pas: tuple[str, ...]) -> str:
    parts = [f"{p}={states[p][i]}" for p, i in zip(pas, where[:-1], strict=True)]
    given = f" | {', '.join(parts)}" if parts else ""
    return f"P({var}={states[var][where[-1]]}{given}) (index {where})"

