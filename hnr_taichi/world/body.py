"""A continuous agent on the occupancy grid: FORWARD 0.25 m, TURN 15 deg, STOP, wall sliding.

Collisions behave like VLN-CE's default (Habitat's navmesh ``try_step`` with sliding): a
forward step that would leave the navigable region advances to the last navigable point along
the step, then slides the remaining displacement along the wall (its component tangent to the
boundary, whose normal is the gradient of the distance-to-obstacle field). The agent never
leaves the navigable region.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np
from scipy import ndimage

from hnr_taichi.geometry import wrap_angle
from hnr_taichi.world.navigation import OccupancyGrid

__all__ = ["Action", "Agent", "AgentState", "StepResult"]

logger = logging.getLogger(__name__)


class Action(IntEnum):
    """Discrete actions, in Habitat's order."""

    STOP = 0
    FORWARD = 1
    TURN_LEFT = 2
    TURN_RIGHT = 3


@dataclass(frozen=True)
class AgentState:
    """Position ``[3]`` on the floor (world frame) and heading (radians CCW from +x)."""

    position: tuple[float, float, float]
    heading: float


@dataclass(frozen=True)
class StepResult:
    """What one action did."""

    state: AgentState
    collided: bool  # the forward step was shortened or deflected by a wall
    stopped: bool  # the agent has called STOP


class Agent:
    """Continuous agent of a given grid's radius.

    Args:
        grid: the world's occupancy grid.
        position: start point ``[2|3]`` (must be navigable).
        heading: start heading in radians.
        forward_step: metres per FORWARD (0.25 in R2R-CE).
        turn_angle_deg: degrees per TURN_LEFT / TURN_RIGHT (15 in R2R-CE, 30 in RxR-CE).
    """

    def __init__(
        self,
        grid: OccupancyGrid,
        position: Any,
        heading: float = 0.0,
        forward_step: float = 0.25,
        turn_angle_deg: float = 15.0,
    ):
        if not isinstance(grid, OccupancyGrid):
            raise TypeError(f"grid: expected an OccupancyGrid, got {type(grid).__name__}")
        p = np.asarray(position, float).reshape(-1)
        if p.shape not in ((2,), (3,)) or not np.isfinite(p).all():
            raise ValueError(f"position: expected a finite point [2] or [3], got {p.tolist()}")
        if not math.isfinite(float(heading)):
            raise ValueError(f"heading: expected a finite angle, got {heading}")
        if not grid.is_navigable(p):
            raise ValueError(f"position: expected a navigable start point, got {p.tolist()}")
        if not (forward_step > 0 and math.isfinite(forward_step)):
            raise ValueError(f"forward_step: expected a positive distance, got {forward_step}")
        self.grid = grid
        self.forward_step = float(forward_step)
        self.turn_angle = math.radians(float(turn_angle_deg))
        self._xy = p[:2].copy()
        self._heading = wrap_angle(float(heading))
        self.stopped = False
        self.n_steps = 0
        dist = ndimage.distance_transform_edt(grid.navigable)
        self._grad = np.stack(np.gradient(dist), axis=-1)  # [nx, ny, 2], points inwards

    @property
    def state(self) -> AgentState:
        return AgentState(
            (float(self._xy[0]), float(self._xy[1]), self.grid.floor_z), self._heading
        )

    @property
    def position(self) -> np.ndarray:
        """``[3]`` current floor point."""
        return np.array([self._xy[0], self._xy[1], self.grid.floor_z])

    @property
    def heading(self) -> float:
        return self._heading

    def place(self, position: Any, heading: float) -> None:
        """Put the agent at ``position`` ``[2|3]`` facing ``heading`` (a graph-level move:
        no action is taken and no collision is checked on the way).

        Raises:
            ValueError: the point is not finite or not navigable, the heading not finite, or
                the agent has already called STOP.
        """
        if self.stopped:
            raise ValueError("position: the agent has already called STOP")
        p = np.asarray(position, float).reshape(-1)
        if p.shape not in ((2,), (3,)) or not np.isfinite(p).all():
            raise ValueError(f"position: expected a finite point [2] or [3], got {p.tolist()}")
        if not math.isfinite(float(heading)):
            raise ValueError(f"heading: expected a finite angle, got {heading}")
        if not self.grid.is_navigable(p):
            raise ValueError(f"position: expected a navigable point, got {p.tolist()}")
        self._xy = p[:2].copy()
        self._heading = wrap_angle(float(heading))

    def step(self, action: Action | int) -> StepResult:
        """Apply one action. Raises ValueError for unknown actions or after STOP."""
        try:
            a = Action(int(action))
        except ValueError as exc:
            raise ValueError(
                f"action: expected one of {[x.name for x in Action]}, got {action!r}"
            ) from exc
        if self.stopped:
            raise ValueError("action: the agent has already called STOP")
        collided = False
        if a == Action.STOP:
            self.stopped = True
        elif a == Action.TURN_LEFT:
            self._heading = wrap_angle(self._heading + self.turn_angle)
        elif a == Action.TURN_RIGHT:
            self._heading = wrap_angle(self._heading - self.turn_angle)
        else:
            delta = self.forward_step * np.array([math.cos(self._heading), math.sin(self._heading)])
            self._xy, collided = self._try_step(self._xy, delta)
        self.n_steps += 1
        return StepResult(self.state, collided, self.stopped)

    # ------------------------------------------------------------------ sliding
    def _advance(self, start: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, float]:
        """Farthest navigable point along ``start + f * delta``, f in [0, 1]; returns (point, f)."""
        if self.grid.segment_navigable(start, start + delta):
            return start + delta, 1.0
        lo, hi = 0.0, 1.0
        for _ in range(14):
            mid = 0.5 * (lo + hi)
            if self.grid.segment_navigable(start, start + mid * delta):
                lo = mid
            else:
                hi = mid
        return start + lo * delta, lo

    def _try_step(self, start: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, bool]:
        p, f = self._advance(start, delta)
        if f >= 1.0:
            return p, False
        rest = (1.0 - f) * delta
        ij = self.grid.cell_of(p)
        nx, ny = self.grid.shape
        ij = np.clip(ij, 0, [nx - 1, ny - 1])
        n = self._grad[ij[0], ij[1]]
        norm = float(np.linalg.norm(n))
        if norm > 1e-9:
            n = n / norm
            into = float(rest @ n)
            if into < 0:
                rest = rest - into * n
        if float(np.linalg.norm(rest)) > 1e-6:
            p, _ = self._advance(p, rest)
        return p, True
