"""Exact, jitted, batched discrete Bayesian networks (variable elimination as einsum).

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
