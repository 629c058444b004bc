"""verify: the filters' laws as properties, the interval certificate, falsification.

- :func:`certify` proves or refutes, by sound interval branch and bound, that every state
  in a box with phi >= 0 admits a control with phi_dot <= -eta phi (:class:`Certificate`);
  SSA's claim, and with ``everywhere=True`` a CBF's, at every state of the box.
- :func:`certify_filter` certifies each index of a filter with the claim its rows make
  (SSA's or a CBF's, with the filter's decay rates) (:class:`FilterCertificate`).
- :func:`certify_jointly` proves or refutes that wherever a filter constrains several
  rows at once, one control meets them all (a witness control per box).
- :func:`falsify` searches for a counterexample by sampling (:class:`Falsification`).
- :func:`synthesize` searches an index family's parameters for one ``certify`` proves.
- :mod:`verify.laws` and :mod:`verify.strategies`: the filters' laws and hypothesis
  strategies; ``python -m verify`` is the command line.
"""

from .certify import Certificate, UnsupportedControlSet, certify
from .claims import FilterCertificate, certify_filter
from .falsify import Falsification, falsify
from .joint import certify_jointly
from .laws import Simulation, simulate
from .synthesize import Synthesis, distance_family, synthesize

__all__ = [
    "Certificate",
    "Falsification",
    "FilterCertificate",
    "Simulation",
    "Synthesis",
    "UnsupportedControlSet",
    "certify",
    "certify_filter",
    "certify_jointly",
    "distance_family",
    "falsify",
    "simulate",
    "synthesize",
]
