"""The names of the ensemblers, their table labels and the paper's Table IV numbers: the one list
every caller reads (registry.py attaches the make_ functions and checks it covers exactly these).
Imports nothing (no jax), so command lines can list the choices before anything heavy loads.
"""

from __future__ import annotations

# (name, table label, paper Table IV % on LIBERO-Spatial (SPEC section 7) or None, needs the
# dataset's action q01 / q99)
ENTRIES = (
    ("cont", "Cont-L1 (whole chunk)", 95.0, False),
    ("ar", "AR (whole discrete chunk)", 96.4, False),
    ("adahorizon", "AdaHorizon", 96.8, False),
    ("act_temporal", "ACT temporal ensembling", 95.2, False),
    ("cogact", "CogACT", 93.6, False),
    ("hybridvla", "HybridVLA (θ=0.8)", 94.2, False),
    ("adahorizon_norm", "AdaHorizon, normalized MAD", None, True),
    ("act_decay", "ACT, weights spanning e^0.99", None, False),
    ("cogact_norm", "CogACT, normalized pose cosine (α=1)", None, True),
)
NAMES = tuple(e[0] for e in ENTRIES)
PAPER_NAMES = tuple(e[0] for e in ENTRIES if e[2] is not None)  # paper Table IV, its order
LABELS = {e[0]: e[1] for e in ENTRIES}
PAPER_PCT = {e[0]: e[2] for e in ENTRIES if e[2] is not None}
NEEDS_STATS = frozenset(e[0] for e in ENTRIES if e[3])
