"""Exact, jitted, batched discrete Bayesian networks (variable elimination as einsum).

The paper's accident network as a lookup table::

    import bn
    p = bn.accident.accident_table()   # f32[4, 2, 4, 4]
    p[bn.accident.pedestrian_bin(10), bn.accident.night_state("21:00"),
      bn.accident.weekday_state("Fri"), bn.accident.WEATHERS.index("rain")]

``p`` is P(Accident="yes" | Pedestrians, Night, Weekday, Weather), indexed by the discretisers'
states (:mod:`bn.accident`). Any network: ``net = bn.read_bif(path)``, then ``bn.posterior(net,
"Accident", {"Pedestrians": 2, "Night": 1})`` gives f[B, |Accident|] for a batch of evidence
rows (state indices or names; scalars broadcast).

Imports nothing else of the project; pgmpy is only needed for ``to_pgmpy``/``from_pgmpy``.
"""

from . import accident
from .bif import BIFError, format_bif, parse_bif, read_bif, write_bif
from .inference import (
    EvidenceError,
    conditional_table,
    evidence_probability,
    joint_table,
    posterior,
)
from .network import SUM_TOLERANCE, Network, NetworkError
from .pgmpy_convert import from_pgmpy, to_pgmpy
from .sampling import forward_sample

__all__ = [
    "BIFError",
    "EvidenceError",
    "Network",
    "NetworkError",
    "SUM_TOLERANCE",
    "accident",
    "conditional_table",
    "evidence_probability",
    "format_bif",
    "forward_sample",
    "from_pgmpy",
    "joint_table",
    "parse_bif",
    "posterior",
    "read_bif",
    "to_pgmpy",
    "write_bif",
]
