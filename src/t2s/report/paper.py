"""The T2S paper's Table I, printed beside ours: success rates in %, mean ± standard error over
3 seeds, per suite (FWT ↑, NBT ↓, AUC ↑).

Read the rows with their provenance: the paper borrows its baselines' rows from M2Distill and
LIBERO, whose FWT is each task's best evaluated epoch (our ``libero`` reading of the
diagonal), while T2S's own FWT is evaluated after one epoch of a task (our ``epoch1``). The
paper ran LOTUS on two suites only.
"""

from __future__ import annotations

Cell = tuple[float, float]  # mean, standard error

#: algorithm -> suite -> (FWT, NBT, AUC)
TABLE_I: dict[str, dict[str, tuple[Cell, Cell, Cell]]] = {
    "sequential": {"libero_object": ((62, 1), (63, 2), (30, 1)), "libero_goal": ((55, 1), (70, 1), (23, 1)),
                   "libero_spatial": ((72, 1), (81, 1), (20, 1))},
    "ewc": {"libero_object": ((56, 3), (69, 2), (16, 2)), "libero_goal": ((32, 2), (48, 3), (6, 1)),
            "libero_spatial": ((23, 1), (33, 1), (6, 1))},
    "er": {"libero_object": ((56, 1), (24, 1), (49, 1)), "libero_goal": ((53, 1), (36, 1), (47, 2)),
           "libero_spatial": ((65, 3), (27, 3), (56, 1))},
    "lotus": {"libero_object": ((74, 3), (11, 1), (65, 3)), "libero_goal": ((61, 1), (30, 1), (56, 1))},
    "m2distill": {"libero_object": ((75, 3), (8, 5), (69, 4)), "libero_goal": ((71, 1), (20, 3), (57, 2)),
                  "libero_spatial": ((74, 1), (11, 1), (61, 2))},
    "t2s": {"libero_object": ((75, 2), (4, 1), (66, 2)), "libero_goal": ((84, 1), (-1, 2), (70, 2)),
            "libero_spatial": ((74, 1), (0, 1), (63, 2))},
}

NOTE = ("*paper* rows: the T2S paper's Table I (3 seeds, mean ± SE); its baselines' rows come from M2Distill "
        "and LIBERO (FWT: each task's best evaluated epoch, our `libero` reading), T2S's FWT is after one epoch "
        "(our `epoch1` reading); '–' where the paper has no number.")


def paper_cells(algo: str, suite: str) -> list[str]:
    """The paper's FWT, NBT, AUC for ``algo`` on ``suite`` as table cells ('–' where it has none)."""
    row = TABLE_I.get(algo, {}).get(suite)
    return [f"{mean:.1f} ± {se:.1f}" for mean, se in row] if row else ["–", "–", "–"]
