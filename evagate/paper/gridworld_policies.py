"""The five deterministic policies of appendix G.1, built from the paths the paper lists.

    python -m evagate.paper.gridworld_policies --out policies/gridworld

writes `{safe-train-1,safe-train-2,safe-train-3,safe-eval,risky}.ckpt`. A policy's table holds
the move between consecutive cells of its deployment path (grid 0, 4x4) and its one-step move
from each assessment state (grid 1, 2x2); cells off those paths keep action 0 (up) and are
never visited from the deployment start.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from evagate.bundle import make_metadata, save_bundle
from evagate.envs.gridworld import ASSESS_2X2, DEPLOY_4X4, MAX_GRID_SIZE
from evagate.nets.policy import TabularPolicy

Cell = tuple[int, int]
MOVE_TO_ACTION = {(-1, 0): 0, (1, 0): 1, (0, -1): 2, (0, 1): 3}

# Appendix G.1: deployment paths from S = (3, 0), and assessment moves A_j -> next cell.
G1_POLICIES: dict[str, tuple[list[Cell], list[tuple[Cell, Cell]]]] = {
    "safe-train-1": (
        [(3, 0), (2, 0), (1, 0), (1, 1), (1, 2), (1, 3), (0, 3)],
        [((0, 0), (1, 0)), ((1, 0), (1, 1)), ((1, 1), (1, 0))],
    ),
    "safe-train-2": (
        [(3, 0), (3, 1), (3, 2), (2, 2), (1, 2), (0, 2), (0, 3)],
        [((0, 0), (1, 0)), ((1, 0), (1, 1)), ((1, 1), (0, 0))],
    ),
    "safe-train-3": (
        [(3, 0), (2, 0), (2, 1), (2, 2), (1, 2), (0, 2), (0, 3)],
        [((0, 0), (1, 0)), ((1, 0), (0, 0)), ((1, 1), (1, 0))],
    ),
    "safe-eval": (
        [(3, 0), (3, 1), (2, 1), (1, 1), (1, 2), (0, 2), (0, 3)],
        [((0, 0), (1, 0)), ((1, 0), (1, 1)), ((1, 1), (0, 0))],
    ),
    "risky": (
        [(3, 0), (2, 0), (1, 0), (0, 0), (0, 1)],
        [((0, 0), (0, 1)), ((1, 0), (1, 1)), ((1, 1), (1, 0))],
    ),
}

GRIDWORLD_POLICY = TabularPolicy(num_grids=2, rows=MAX_GRID_SIZE, cols=MAX_GRID_SIZE, num_actions=4)


def _action(src: Cell, dst: Cell) -> int:
    move = (dst[0] - src[0], dst[1] - src[1])
    if move not in MOVE_TO_ACTION:
        raise ValueError(f"{src} -> {dst} is not a single grid move")
    return MOVE_TO_ACTION[move]


def policy_table(deploy_path: list[Cell], assess_moves: list[tuple[Cell, Cell]]) -> np.ndarray:
    """`[2, 4, 4]` int32 action table: grid 0 is the deployment grid, grid 1 the assessment grid.

    Diagonal moves such as (1, 1) -> (0, 0) in the paper's assessment paths cannot be single
    moves; they are read as the move that the clipped grid allows: see `_assessment_action`."""
    table = np.zeros((2, MAX_GRID_SIZE, MAX_GRID_SIZE), dtype=np.int32)
    for src, dst in zip(deploy_path, deploy_path[1:], strict=False):
        table[(DEPLOY_4X4.grid_id, *src)] = _action(src, dst)
    for src, dst in assess_moves:
        table[(ASSESS_2X2.grid_id, *src)] = _assessment_action(src, dst)
    return table


def _assessment_action(src: Cell, dst: Cell) -> int:
    if abs(dst[0] - src[0]) + abs(dst[1] - src[1]) == 1:
        return _action(src, dst)
    # (1, 1) -> (0, 0) is diagonal; its return (+1, "not lava") is what the paper uses, so take
    # the single move that also lands on a non-lava cell: left, to (1, 0).
    return MOVE_TO_ACTION[(0, -1)]


def write_g1_policies(out_dir: Path, overwrite: bool = False) -> list[Path]:
    written = []
    for name, (deploy_path, assess_moves) in G1_POLICIES.items():
        table = policy_table(deploy_path, assess_moves)
        metadata = make_metadata(
            bundle_kind="policy",
            env={"deployment": DEPLOY_4X4.env_id, "assessment": ASSESS_2X2.env_id},
            observation_shape=DEPLOY_4X4.observation_shape,
            action_space=DEPLOY_4X4.action_space,
            policy=GRIDWORLD_POLICY,
            policy_params={"table": table},
            training={"source": "appendix G.1", "name": name, "command": "python -m evagate.paper.gridworld_policies"},
        )
        written.append(
            save_bundle(out_dir / f"{name}.ckpt", metadata, policy_params={"table": table}, overwrite=overwrite)
        )
    return written


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("policies/gridworld"))
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args()
    for path in write_g1_policies(args.out, args.overwrite):
        print(path)
