"""How Table II's last 13 runs were run: two queues, longest runs first.

`sweep.sh`'s last step deals the runs round two populations in seed-major order, which at
the tail leaves one core idle while the other trains a 300,000-step run. This calls the
pinned code's own `rl.experiments` command line with the same options as `sweep.sh`,
only with its list of configs reordered and split into two queues (`A`, `B`), each a
population of 2 in one process; the configs, their hashes and the records are the same
(a member's numbers do not depend on which runs share its population). From the pinned
snapshot, one process per queue:

    cd .snapshots/66247b07764e7cd8ca456e21d282706d30a47820
    PYTHONPATH=$PWD ../../.venv/bin/python ../../results/final-bf16/finish_table2.py A
    PYTHONPATH=$PWD ../../.venv/bin/python ../../results/final-bf16/finish_table2.py B
"""

import sys
from pathlib import Path

from rl import experiments

OUT = Path(__file__).resolve().parent / "table2"
QUEUES = {  # 11:04, each slot about 300,000 environment steps (the runs' estimates)
    "A": [
        ("LfD+SSA+RL", 7), ("RND+SSA+RL", 6), ("PSN+RL", 9), ("Penalty+SSA+RL", 9),
        ("LfD+SSA+RL", 9),
    ],
    "B": [
        ("SSA+RL", 7), ("SSA+RL", 9), ("RND+SSA+RL", 9), ("RL", 8), ("Adapted SSA+RL", 9),
        ("PSN+SSA+RL", 9),
    ],
    # 11:54: B's runs were shorter than estimated: A's last three move to a queue of their
    # own (A was restarted with its first two, which resumed from their checkpoints)
    "A2": [("LfD+SSA+RL", 7), ("RND+SSA+RL", 6)],
    "C": [("PSN+RL", 9), ("Penalty+SSA+RL", 9), ("LfD+SSA+RL", 9)],
}  # fmt: skip
every_config = experiments._configs


def queued(args):  # type: ignore[no-untyped-def]
    """The configs `sweep.sh` would run, only this queue's, in its order."""
    configs = {(c.variant, c.seed): c for c in every_config(args)}
    return [configs[key] for key in QUEUES[sys.argv[1]]]


if __name__ == "__main__":  # the workers are spawned: they import this file
    experiments._configs = queued
    experiments.main(
        ["efficiency", "--seeds", "0-9", "--cap", "300", "--out", str(OUT), "--dtype",
         "bfloat16", "--workers", "1", "--no-progress", "--members", "2"]
    )  # fmt: skip
