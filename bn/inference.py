"""Exact inference by variable elimination, written as one einsum contraction.

For a query signature (output variables, hard-evidence variables, soft-evidence variables) the
network is pruned to the ancestors of those variables (barren nodes sum to one and drop out),
every CPT becomes an einsum operand labelled by its variables, and the evidence rows enter with
a shared batch label ``B``: soft evidence as ``[B, states]`` likelihood operands, hard evidence
either as ``[B, states]`` one-hot operands or by gathering the CPT slices of each row's states
(whichever gives the cheaper contraction). ``opt_einsum`` picks the contraction order once per
signature; the plan and its jitted executor are cached on the network, so later calls with the
same signature only run the compiled contraction (one retrace per new batch size or dtype).

Floats are float32 unless ``jax_enable_x64`` is on, then float64. Products are not rescaled: in
float32 an evidence row of probability below ~1e-38 underflows to 0 (NaN posterior); use
float64 for very unlikely evidence.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import opt_einsum as oe

from .network import Network, NetworkError

__all__ = [
    "EvidenceError",
    "conditional_table",
    "evidence_probability",
    "joint_table",
    "posterior",
]

_PLAN_BATCH = 1024
"""Nominal batch size used when choosing the contraction order (the order is reused for all B)."""

_MAX_TABLE_ENTRIES = 1 << 28
"""Refuse to build tables larger than this (2**28 entries, 2 GiB in float64)."""


class EvidenceError(ValueError):
    """Bad query or evidence: unknown variable, state index out of range, wrong shape or dtype."""


# ------------------------------------------------------------------------------------ plans
@dataclass(frozen=True)
class _Factor:
    """One CPT operand: axes of the CPT moved so hard-evidence axes come first, then gathered."""

    var: str
    perm: tuple[int, ...]  # transpose of the CPT: hard-evidence axes first
    hard: tuple[int, ...]  # positions in plan.hard of the gathered axes (in perm order)
    labels: tuple[int, ...]  # labels of the operand after gathering (batch label first if any)


@dataclass(frozen=True)
class _Evidence:
    """One evidence operand: one-hot and/or likelihood of a variable, or a gathered likelihood."""

    hard: int | None  # position in plan.hard
    soft: int | None  # position in plan.soft
    card: int
    pick: bool  # gather mode: the likelihood of a hard-evidence variable at the row's state


@dataclass(frozen=True)
class _Plan:
    """A cached contraction: operands, labels, path and the jitted executor."""

    factors: tuple[_Factor, ...]  # CPT operands, in topological order
    evidence: tuple[_Evidence, ...]  # evidence operands, after the CPTs
    outputs: tuple[str, ...]
    hard: tuple[str, ...]
    soft: tuple[str, ...]
    gather: bool  # hard evidence applied by indexing CPTs (else by one-hot operands)
    labels: tuple[tuple[int, ...], ...]  # per operand: CPTs first, then evidence
    out_labels: tuple[int, ...]
    path: tuple[tuple[int, ...], ...]
    flops: float  # estimated cost for a batch of _PLAN_BATCH rows
    largest_intermediate: float
    jitted: Any = None

    @property
    def variables(self) -> tuple[str, ...]:
        return tuple(f.var for f in self.factors)


def _formulate(net: Network, order, hard, soft, gather: bool):
    """Operands and labels of the contraction; labels are positions in ``order``, batch last."""
    label = {v: i for i, v in enumerate(order)}
    batch = len(order)
    hard_pos = {v: i for i, v in enumerate(hard)} if gather else {}
    factors = []
    for v in order:
        scope = (*net.parents[v], v)
        first = [i for i, x in enumerate(scope) if x in hard_pos]
        rest = [i for i, x in enumerate(scope) if x not in hard_pos]
        labs = tuple(label[scope[i]] for i in rest)
        if first:
            labs = (batch, *labs)
        factors.append(_Factor(v, tuple(first + rest), tuple(hard_pos[scope[i]] for i in first),
                               labs))
    evidence, ev_labels = [], []
    hard_index = {v: i for i, v in enumerate(hard)}
    soft_index = {v: i for i, v in enumerate(soft)}
    for v in sorted(set(hard) | set(soft)):
        h, sp = hard_index.get(v), soft_index.get(v)
        if gather and sp is None:
            continue
        pick = gather and h is not None
        evidence.append(_Evidence(h, sp, net.cardinality(v), pick))
        ev_labels.append((batch,) if pick else (batch, label[v]))
    return tuple(factors), tuple(evidence), [f.labels for f in factors] + ev_labels


def _plan(net: Network, outputs: tuple[str, ...], hard: tuple[str, ...],
          soft: tuple[str, ...]) -> _Plan:
    """Build (or fetch from ``net``'s cache) the contraction for one query signature.

    The network is pruned to the ancestors of the outputs and the evidence. Hard evidence is
    applied either as one-hot ``[B, states]`` operands or by gathering (each CPT containing
    hard-evidence variables is indexed at the row's states, so those variables leave the
    contraction and the CPT gains the batch axis); the formulation with the cheaper
    contraction path (estimated for _PLAN_BATCH rows) is kept. Soft evidence adds
    ``[B, states]`` likelihood operands.
    """
    key = ("plan", outputs, hard, soft)
    cached = net._cache.get(key)
    if cached is not None:
        return cached
    keep = net.ancestors((*outputs, *hard, *soft))
    order = tuple(v for v in net.topological_order if v in keep)
    batch = len(order)
    label = {v: i for i, v in enumerate(order)}
    sizes = {label[v]: net.cardinality(v) for v in order}
    sizes[batch] = _PLAN_BATCH
    if hard or soft:
        out_labels = (batch, *(label[v] for v in outputs))
    else:
        out_labels = tuple(label[v] for v in outputs)
    best = None
    for gather in (True, False) if hard else (False,):
        factors, evidence, labels = _formulate(net, order, hard, soft, gather)
        path, info = _contract_path(labels, out_labels, sizes)
        cand = _Plan(factors, evidence, outputs, hard, soft, gather, tuple(map(tuple, labels)),
                     out_labels, tuple(map(tuple, path)), float(info.opt_cost),
                     float(info.largest_intermediate))
        if best is None or cand.flops < best.flops:
            best = cand
    plan = _Plan(**{**best.__dict__, "jitted": jax.jit(_executor(best))})
    net._cache[key] = plan
    return plan


def _contract_path(labels, out_labels, sizes):
    sym = oe.get_symbol
    eq = ",".join("".join(sym(i) for i in lab) for lab in labels)
    eq += "->" + "".join(sym(i) for i in out_labels)
    shapes = [tuple(sizes[i] for i in lab) for lab in labels]
    n = len(labels)
    if n <= 10:
        optimize = "dp"
    elif n <= 400:
        optimize = oe.RandomGreedy(max_repeats=32)
    else:
        optimize = "greedy"
    if n == 1:
        return [(0,)], _Info(0.0, float(np.prod(shapes[0])))
    path, info = oe.contract_path(eq, *shapes, shapes=True, optimize=optimize)
    return path, info


@dataclass(frozen=True)
class _Info:
    opt_cost: float
    largest_intermediate: float


def _contract(operands, labels, out_labels, path, einsum):
    """Run a pairwise contraction path; ``einsum`` is np.einsum or jnp.einsum."""
    ops = list(operands)
    labs = [tuple(lab) for lab in labels]
    for step in path:
        picked = sorted(step, reverse=True)
        step_ops = [ops.pop(i) for i in picked]
        step_labs = [labs.pop(i) for i in picked]
        rest = set(out_labels).union(*labs) if labs else set(out_labels)
        seen = dict.fromkeys(lab for sl in step_labs for lab in sl)
        new = tuple(lab for lab in seen if lab in rest)
        ops.append(_pair(step_ops, step_labs, new, einsum))
        labs.append(new)
    (result,) = ops
    return _pair([result], [labs[0]], tuple(out_labels), einsum)


def _pair(ops, labs, out, einsum):
    """One contraction step (one or two operands) with locally renamed labels."""
    if len(ops) == 1 and labs[0] == out:
        return ops[0]
    letters: dict[int, str] = {}
    for lab in labs:
        for i in lab:
            letters.setdefault(i, oe.get_symbol(len(letters)))  # a-z, A-Z, then unicode
    eq = ",".join("".join(letters[i] for i in lab) for lab in labs)
    eq += "->" + "".join(letters[i] for i in out)
    if einsum is np.einsum:
        if len(letters) > 52:  # np.einsum only takes ASCII letters
            raise EvidenceError(f"a contraction step over {len(letters)} variables is too "
                                "large for the NumPy table path (at most 52)")
        return np.einsum(eq, *ops, optimize=len(ops) > 1)
    return einsum(eq, *ops, precision=jax.lax.Precision.HIGHEST)


def _executor(plan: _Plan):
    """Build f(cpts, hard_idx, soft_lik) -> unnormalised joint f[B, *outputs] (or f[*outputs])."""

    def run(cpts, hard_idx, soft_lik):
        dtype = cpts[0].dtype
        ops = []
        for f, cpt in zip(plan.factors, cpts, strict=True):
            if f.hard:
                cpt = jnp.transpose(cpt, f.perm)[tuple(hard_idx[i] for i in f.hard)]
            ops.append(cpt)
        for ev in plan.evidence:
            if ev.pick:
                lik = soft_lik[ev.soft].astype(dtype)
                op = jnp.take_along_axis(lik, hard_idx[ev.hard][:, None], axis=1)[:, 0]
            else:
                op = None
                if ev.hard is not None:
                    op = jax.nn.one_hot(hard_idx[ev.hard], ev.card, dtype=dtype)
                if ev.soft is not None:
                    lik = soft_lik[ev.soft].astype(dtype)
                    op = lik if op is None else op * lik
            ops.append(op)
        return _contract(ops, plan.labels, plan.out_labels, plan.path, jnp.einsum)

    return run


def _float_dtype():
    return jax.dtypes.canonicalize_dtype(np.float64)


def _device_cpts(net: Network, factors: tuple[str, ...], dtype) -> tuple:
    key = ("cpts", np.dtype(dtype).name)
    store = net._cache.setdefault(key, {})
    out = []
    for v in factors:
        if v not in store:
            with jax.ensure_compile_time_eval():  # concrete even when called under jit
                store[v] = jax.device_put(np.asarray(net.cpts[v], dtype=dtype))
        out.append(store[v])
    return tuple(out)


# --------------------------------------------------------------------------------- evidence
def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _hard_array(net: Network, var: str, value):
    """Validate hard evidence for ``var``: state name(s) or integer index array of ndim <= 1."""
    card = net.cardinality(var)
    if isinstance(value, str):
        try:
            return np.asarray(net.state_index(var, value), dtype=np.int32)
        except NetworkError as e:
            raise EvidenceError(f"evidence for {var!r}: {e}") from None
    if isinstance(value, jax.Array):
        arr = value
    else:
        arr = np.asarray(value)
        if arr.dtype.kind in "UO":
            try:
                lookup = {s: i for i, s in enumerate(net.states[var])}
                arr = np.vectorize(lambda s: lookup[s], otypes=[np.int32])(arr)
            except KeyError as e:
                raise EvidenceError(f"evidence for {var!r}: unknown state {e.args[0]!r}; "
                                    f"states are {net.states[var]}") from None
    if arr.ndim > 1:
        raise EvidenceError(f"evidence for {var!r} must be a scalar or a 1-d array of state "
                            f"indices, got shape {arr.shape}")
    kind = np.dtype(arr.dtype).kind
    if kind not in "iub":
        raise EvidenceError(f"evidence for {var!r} must be integer state indices, got dtype "
                            f"{arr.dtype}")
    if not _is_tracer(arr) and arr.size:
        lo, hi = int(arr.min()), int(arr.max())
        if lo < 0 or hi >= card:
            bad = lo if lo < 0 else hi
            raise EvidenceError(f"evidence for {var!r}: state index {bad} out of range "
                                f"0..{card - 1} (states {net.states[var]})")
    return arr.astype(np.int32) if isinstance(arr, np.ndarray) else arr.astype(jnp.int32)


def _soft_array(net: Network, var: str, value):
    """Validate soft evidence for ``var``: likelihoods f[states] or f[B, states], >= 0."""
    card = net.cardinality(var)
    arr = value if isinstance(value, jax.Array) else np.asarray(value)
    if np.dtype(arr.dtype).kind not in "iubf":
        raise EvidenceError(f"soft evidence for {var!r} must be real likelihoods, got dtype "
                            f"{arr.dtype}")
    if arr.ndim not in (1, 2) or arr.shape[-1] != card:
        raise EvidenceError(f"soft evidence for {var!r} must have shape ({card},) or "
                            f"(B, {card}), got {arr.shape}")
    if not _is_tracer(arr) and arr.size:
        host = np.asarray(arr, dtype=np.float64)
        if not np.isfinite(host).all() or (host < 0).any():
            raise EvidenceError(f"soft evidence for {var!r} must be finite and >= 0, got "
                                f"min {host.min()!r}")
    return arr


def _batch_size(hard: dict, soft: dict) -> int:
    sizes = {}
    for kind, d, nd in (("evidence", hard, 1), ("soft evidence", soft, 2)):
        for v, a in d.items():
            if a.ndim == nd:
                sizes[f"{kind} {v!r}"] = a.shape[0]
    distinct = set(sizes.values())
    if len(distinct) > 1:
        raise EvidenceError("evidence rows disagree on the batch size: "
                            + ", ".join(f"{k} has {n}" for k, n in sizes.items()))
    return distinct.pop() if distinct else 1


def _prepare(net: Network, outputs: tuple[str, ...], evidence, soft_evidence):
    if not isinstance(net, Network):
        raise TypeError(f"expected a bn.Network, got {type(net).__name__}")
    evidence = {} if evidence is None else evidence
    soft_evidence = {} if soft_evidence is None else soft_evidence
    for name, d in (("evidence", evidence), ("soft_evidence", soft_evidence)):
        if not isinstance(d, Mapping):
            raise EvidenceError(f"{name} must be a mapping variable -> values, got "
                                f"{type(d).__name__}")
    hard = {}
    for v, val in evidence.items():
        _known(net, v, "evidence variable")
        if v in outputs:
            raise EvidenceError(f"variable {v!r} is both queried and given as hard evidence")
        hard[v] = _hard_array(net, v, val)
    soft = {}
    for v, val in soft_evidence.items():
        _known(net, v, "soft-evidence variable")
        soft[v] = _soft_array(net, v, val)
    b = _batch_size(hard, soft)
    hard_names, soft_names = tuple(sorted(hard)), tuple(sorted(soft))
    plan = _plan(net, outputs, hard_names, soft_names)
    xp_h = [jnp.broadcast_to(hard[v], (b,)) if hard[v].ndim == 0 else hard[v]
            for v in hard_names]
    xp_s = [jnp.broadcast_to(soft[v], (b, net.cardinality(v))) if soft[v].ndim == 1
            else soft[v] for v in soft_names]
    return plan, tuple(xp_h), tuple(xp_s), b


def _known(net: Network, var, role: str) -> str:
    try:
        return net.check_variable(var, role)
    except NetworkError as e:
        raise EvidenceError(str(e)) from None


def _run(net: Network, outputs: tuple[str, ...], evidence, soft_evidence):
    dtype = _float_dtype()
    if not outputs and not evidence and not soft_evidence:
        return jnp.ones((1,), dtype)  # P(no evidence) = 1
    plan, hard, soft, b = _prepare(net, outputs, evidence, soft_evidence)
    cpts = _device_cpts(net, plan.variables, dtype)
    joint = plan.jitted(cpts, hard, soft)
    if not (plan.hard or plan.soft):
        joint = jnp.broadcast_to(joint[None], (b, *joint.shape))
    return joint


# ------------------------------------------------------------------------------- public API
def posterior(net: Network, query: str, evidence: Mapping[str, Any] | None = None,
              soft_evidence: Mapping[str, Any] | None = None) -> jax.Array:
    """Posterior P(query | evidence) for every evidence row: f[B, |query|].

    Args:
      net: the network.
      query: name of the queried variable.
      evidence: hard evidence, variable -> state index (int scalar or i[B]; a state name or
        array of names also works). Scalars broadcast over the batch.
      soft_evidence: likelihood evidence, variable -> f[|var|] or f[B, |var|], entries >= 0
        (need not sum to 1); the row's prior is multiplied by the likelihood. May be combined
        with hard evidence and may be given on the query variable.

    Returns:
      f[B, |query|] (B = 1 when nothing is batched), rows summing to 1. Rows whose evidence
      has probability 0 (impossible evidence, e.g. against a deterministic zero) are NaN.
      float32, or float64 when ``jax_enable_x64`` is on. Works inside ``jax.jit`` (range checks
      of traced indices are skipped; an out-of-range traced index gives a NaN row).
    """
    query = _query_name(net, query)
    joint = _run(net, (query,), evidence, soft_evidence)
    return joint / joint.sum(axis=-1, keepdims=True)


def evidence_probability(net: Network, evidence: Mapping[str, Any] | None = None,
                         soft_evidence: Mapping[str, Any] | None = None) -> jax.Array:
    """Probability of the evidence, one value per row: f[B].

    Hard evidence contributes P(var = state); soft evidence contributes the expected likelihood
    sum_x P(x, ...) * lik(x). Arguments as in ``posterior``; no evidence gives ones(1).
    """
    return _run(net, (), evidence, soft_evidence)


def _query_name(net: Network, query) -> str:
    if not isinstance(query, str):
        raise EvidenceError(f"query must be one variable name, got {query!r}")
    return _known(net, query, "query variable")


def joint_table(net: Network, variables: Sequence[str]) -> np.ndarray:
    """Exact marginal joint P(variables): f64[|v1|, ..., |vk|], computed with NumPy in float64."""
    if isinstance(variables, str):
        raise EvidenceError(f"variables must be a sequence of names, got the string {variables!r}")
    variables = tuple(_known(net, v, "table variable") for v in variables)
    if len(set(variables)) != len(variables):
        raise EvidenceError(f"variables listed twice in {variables!r}")
    if not variables:
        return np.ones(())
    size = int(np.prod([net.cardinality(v) for v in variables], dtype=np.float64))
    if size > _MAX_TABLE_ENTRIES:
        raise EvidenceError(f"table over {variables!r} would have {size} entries, more than "
                            f"{_MAX_TABLE_ENTRIES}")
    plan = _plan(net, variables, (), ())
    ops = [net.cpts[v] for v in plan.variables]
    return np.asarray(_contract(ops, plan.labels, plan.out_labels, plan.path, np.einsum),
                      dtype=np.float64)


def conditional_table(net: Network, query: str, given: Sequence[str]) -> np.ndarray:
    """Table of P(query | given) for all state combinations: f64[|g1|, ..., |gk|, |query|].

    ``table[s_g1, ..., s_gk, s_query] = P(query = s_query | g1 = s_g1, ...)``; computed once,
    exactly, in float64 with NumPy (independent of the JAX x64 flag). Combinations of ``given``
    with probability 0 give NaN rows.
    """
    query = _query_name(net, query)
    if isinstance(given, str):
        given = (given,)
    given = tuple(given)
    if query in given:
        raise EvidenceError(f"query variable {query!r} is also in given {given!r}")
    joint = joint_table(net, (*given, query))
    with np.errstate(invalid="ignore", divide="ignore"):
        return joint / joint.sum(axis=-1, keepdims=True)
