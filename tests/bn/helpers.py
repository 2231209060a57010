"""Helpers for the bn tests: pgmpy example models, sampling, brute-force enumeration."""

import gzip
import itertools
import warnings
from pathlib import Path

import numpy as np


def example_models_dir() -> Path | None:
    """pgmpy's shipped bnlearn networks (``pgmpy/utils/example_models``), or None."""
    try:
        import pgmpy
    except ImportError:
        return None
    d = Path(pgmpy.__file__).parent / "utils" / "example_models"
    return d if d.is_dir() else None


def small_example_networks(max_vars: int = 40) -> list[str]:
    """Names of the shipped .bif.gz networks with at most ``max_vars`` variables."""
    d = example_models_dir()
    if d is None:
        return []
    out = []
    for f in sorted(d.glob("*.bif.gz")):
        with gzip.open(f, "rt") as fh:
            n = sum(1 for line in fh if line.startswith("variable "))
        if n <= max_vars:
            out.append(f.name[: -len(".bif.gz")])
    return out


def pgmpy_model(name: str):
    """pgmpy's own reading of a shipped network (its BIFReader: an independent parser)."""
    from pgmpy.readwrite import BIFReader

    path = example_models_dir() / f"{name}.bif.gz"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with gzip.open(path, "rt") as fh:
            return BIFReader(string=fh.read()).get_model()


def brute_force_joint(net) -> tuple[tuple[str, ...], np.ndarray]:
    """Full joint P(all variables) by enumerating every assignment: (names, f64[|v1|, ...])."""
    names = net.variables
    cards = [net.cardinality(v) for v in names]
    joint = np.zeros(cards)
    for assign in itertools.product(*(range(c) for c in cards)):
        value = dict(zip(names, assign, strict=True))
        p = 1.0
        for v in names:
            p *= net.cpts[v][tuple(value[q] for q in net.parents[v]) + (value[v],)]
        joint[assign] = p
    return names, joint


def brute_force_posterior(net, query, hard=None, soft=None) -> tuple[np.ndarray, float]:
    """P(query | evidence) and P(evidence) for one row, by summing the enumerated joint."""
    names, joint = brute_force_joint(net)
    weighted = joint.copy()
    for v, s in (hard or {}).items():
        mask = np.zeros(net.cardinality(v))
        mask[s] = 1.0
        shape = [1] * len(names)
        shape[names.index(v)] = -1
        weighted = weighted * mask.reshape(shape)
    for v, lik in (soft or {}).items():
        shape = [1] * len(names)
        shape[names.index(v)] = -1
        weighted = weighted * np.asarray(lik, dtype=float).reshape(shape)
    qa = names.index(query)
    marg = weighted.sum(axis=tuple(i for i in range(len(names)) if i != qa))
    pe = marg.sum()
    with np.errstate(invalid="ignore", divide="ignore"):
        return marg / pe, pe


def random_network(seed: int, n_vars: int, max_card: int = 3, max_parents: int = 3,
                   zero_fraction: float = 0.0):
    """A random valid network: random DAG declared in shuffled order, Dirichlet CPTs.

    With ``zero_fraction`` > 0 some CPT entries are exact zeros (every column keeps one
    positive entry), so deterministic relations appear.
    """
    import bn

    rng = np.random.default_rng(seed)
    names = [f"V{i}" for i in range(n_vars)]
    cards = {v: int(rng.integers(1, max_card + 1)) for v in names}
    parents = {}
    for i, v in enumerate(names):
        k = int(rng.integers(0, min(i, max_parents) + 1))
        parents[v] = tuple(names[j] for j in sorted(rng.choice(i, size=k, replace=False)))
    cpts = {}
    for v in names:
        shape = (*(cards[p] for p in parents[v]), cards[v])
        table = rng.dirichlet(np.ones(cards[v]), size=shape[:-1]).reshape(shape)
        if zero_fraction:
            zero = rng.random(shape) < zero_fraction
            keep = rng.integers(0, cards[v], size=shape[:-1])
            np.put_along_axis(zero, keep[..., None], False, axis=-1)
            table = np.where(zero, 0.0, table)
            table = table / table.sum(axis=-1, keepdims=True)
        cpts[v] = table
    order = [str(v) for v in rng.permutation(names)]
    states = {v: tuple(f"s{j}" for j in range(cards[v])) for v in order}
    return bn.Network(states, parents, cpts, name=f"random{seed}")
