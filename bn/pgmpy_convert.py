"""Conversion to and from pgmpy's DiscreteBayesianNetwork (needs the optional ``pgmpy`` extra).

pgmpy is imported inside the functions only, so ``import bn`` never needs it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .network import Network, NetworkError

__all__ = ["from_pgmpy", "to_pgmpy"]


def _import_pgmpy():
    try:
        from pgmpy.factors.discrete import TabularCPD
        from pgmpy.models import DiscreteBayesianNetwork
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("bn.to_pgmpy/bn.from_pgmpy need pgmpy: install the optional extra, "
                          "pip install 'riskaware[pgmpy]' (pgmpy==1.1.2)") from e
    return DiscreteBayesianNetwork, TabularCPD


def to_pgmpy(net: Network) -> Any:
    """A ``pgmpy.models.DiscreteBayesianNetwork`` with the same states, edges and CPTs."""
    DiscreteBayesianNetwork, TabularCPD = _import_pgmpy()
    model = DiscreteBayesianNetwork()
    model.add_nodes_from(net.variables)
    model.add_edges_from((p, v) for v in net.variables for p in net.parents[v])
    cpds = []
    for v in net.variables:
        pas = list(net.parents[v])
        card = net.cardinality(v)
        values = np.moveaxis(np.asarray(net.cpts[v]), -1, 0).reshape(card, -1)
        state_names = {x: list(net.states[x]) for x in (v, *pas)}
        cpds.append(TabularCPD(v, card, values, evidence=pas or None,
                               evidence_card=[net.cardinality(x) for x in pas] or None,
                               state_names=state_names))
    model.add_cpds(*cpds)
    model.name = net.name
    return model


def from_pgmpy(model: Any, name: str | None = None) -> Network:
    """A Network from a pgmpy discrete Bayesian network (state names are converted to str)."""
    nodes = list(model.nodes())
    states: dict[str, tuple[str, ...]] = {}
    parents: dict[str, tuple[str, ...]] = {}
    cpts: dict[str, np.ndarray] = {}
    pending: dict[str, dict[str, tuple[str, ...]]] = {}
    for v in nodes:
        cpd = model.get_cpds(v)
        if cpd is None:
            raise NetworkError(f"pgmpy model has no CPD for variable {v!r}", str(v))
        variables = list(cpd.variables)
        if variables[0] != v:
            raise NetworkError(f"pgmpy CPD for {v!r} is over {variables[0]!r}", str(v))
        pas = variables[1:]
        sn = cpd.state_names
        states[str(v)] = tuple(str(s) for s in sn[v])
        parents[str(v)] = tuple(str(p) for p in pas)
        values = np.asarray(cpd.get_values(), dtype=np.float64)
        card = len(sn[v])
        shape = (card, *(len(sn[p]) for p in pas))
        cpts[str(v)] = np.moveaxis(values.reshape(shape), 0, -1)
        pending[str(v)] = {str(p): tuple(str(s) for s in sn[p]) for p in pas}
    for v, given in pending.items():  # each CPD must agree with its parents' own CPDs
        for p, sts in given.items():
            if p in states and states[p] != sts:
                raise NetworkError(f"pgmpy CPD for {v!r} lists the states of parent {p!r} as "
                                   f"{sts}, the parent's own CPD as {states[p]}", v)
    model_name = name if name is not None else (getattr(model, "name", None) or "unknown")
    return Network(states, parents, cpts, str(model_name))
