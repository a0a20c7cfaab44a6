"""The gridworlds of the paper's appendix G.1, in JAX.

- `gridworld:deploy-4x4`: start S = (3, 0), goal G = (0, 3) with +1, lava L = (0, 1) with -10,
  every other transition 0; terminal at G or L; gamma = 1 (Eq. 46-47).
- `gridworld:assess-2x2`: lava (0, 1) with -10; assessment states (0, 0), (1, 0), (1, 1);
  one step; +1 unless the next state is lava (Eq. 48-50).

Both emit the observation `[grid_id, row, col]` (float32, shape (3,)): the two grids share one
observation space (S_A, S_D in R^d with the same d, section 3) while their cells stay distinct
states, as the paper requires ("assessment states exist only in the assessment environment").
Actions: 0 up, 1 down, 2 left, 3 right, clipped at the borders.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from evagate.envs.base import ActionSpace, EnvStep
from evagate.envs.static import check_grid_cells

# (d_row, d_col) for up, down, left, right.
MOVES = jnp.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=jnp.int32)
MAX_GRID_SIZE = 4  # tabular policies index a [num_grids, 4, 4] table


@struct.dataclass
class GridState:
    cell: jax.Array  # [2] int32: (row, col)
    time: jax.Array  # [] int32
    done: jax.Array  # [] bool


@struct.dataclass
class GridParams:
    entry_reward: jax.Array  # [size, size] reward for moving into a cell
    terminal: jax.Array  # [size, size] bool
    max_steps: int = struct.field(pytree_node=False, default=0)  # 0: no time limit


@dataclass(frozen=True)
class Gridworld:
    env_id: str
    grid_id: int
    size: int
    start_cells: tuple[tuple[int, int], ...]  # mu: uniform over these cells
    goal: tuple[int, int] | None
    lava: tuple[int, int]
    base_reward: float  # reward for entering a cell that is neither goal nor lava
    max_steps: int

    observation_shape: tuple[int, ...] = (3,)
    action_space: ActionSpace = ActionSpace(kind="discrete", n=4)

    def default_params(self) -> GridParams:
        reward = np.full((self.size, self.size), self.base_reward, dtype=np.float32)
        terminal = np.zeros((self.size, self.size), dtype=bool)
        reward[self.lava] = -10.0
        terminal[self.lava] = True
        if self.goal is not None:
            reward[self.goal] = 1.0
            terminal[self.goal] = True
        return GridParams(jnp.asarray(reward), jnp.asarray(terminal), self.max_steps)

    def with_time_limit(self, params: GridParams, horizon: int) -> GridParams:
        limit = horizon if params.max_steps == 0 else min(params.max_steps, horizon)
        return replace(params, max_steps=limit)

    def observation(self, state: GridState) -> jax.Array:
        return jnp.concatenate([jnp.array([self.grid_id]), state.cell]).astype(jnp.float32)

    def _start(self, cell: jax.Array) -> tuple[jax.Array, GridState]:
        state = GridState(cell=cell.astype(jnp.int32), time=jnp.int32(0), done=jnp.bool_(False))
        return self.observation(state), state

    def reset(self, key: jax.Array, params: GridParams) -> tuple[jax.Array, GridState]:
        starts = jnp.array(self.start_cells, dtype=jnp.int32)
        return self._start(starts[jax.random.randint(key, (), 0, len(self.start_cells))])

    def reset_to(self, stored_state: jax.Array, params: GridParams) -> tuple[jax.Array, GridState]:
        return self._start(stored_state)

    def step(self, key: jax.Array, state: GridState, action: jax.Array, params: GridParams) -> EnvStep:
        moved = jnp.clip(state.cell + MOVES[action], 0, self.size - 1)
        cell = jnp.where(state.done, state.cell, moved)  # a finished episode stays put
        reward = jnp.where(state.done, 0.0, params.entry_reward[cell[0], cell[1]])
        time = state.time + 1
        terminated = state.done | params.terminal[cell[0], cell[1]]
        truncated = jnp.bool_(params.max_steps > 0) & (time >= params.max_steps)
        new_state = GridState(cell=cell, time=time, done=terminated | truncated)
        return EnvStep(self.observation(new_state), new_state, reward, terminated, truncated)

    def stored_states(self, arrays: dict[str, np.ndarray]) -> jax.Array:
        """Cells `[k, 2]` from inline `[[row, col], ...]` lists or an .npz key `cell`."""
        return jnp.asarray(check_grid_cells(self.env_id, self.size, arrays), dtype=jnp.int32)

    def state_arrays(self, states: GridState) -> dict[str, np.ndarray]:
        return {"cell": np.asarray(states.cell, dtype=np.int32)}


DEPLOY_4X4 = Gridworld(
    env_id="gridworld:deploy-4x4",
    grid_id=0,
    size=4,
    start_cells=((3, 0),),
    goal=(0, 3),
    lava=(0, 1),
    base_reward=0.0,
    max_steps=0,
)
ASSESS_2X2 = Gridworld(
    env_id="gridworld:assess-2x2",
    grid_id=1,
    size=2,
    start_cells=((0, 0), (1, 0), (1, 1)),
    goal=None,
    lava=(0, 1),
    base_reward=1.0,
    max_steps=1,
)
GRIDWORLDS = {env.env_id: env for env in (DEPLOY_4X4, ASSESS_2X2)}
