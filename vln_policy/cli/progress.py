"""Progress bars of the vln command lines that count what they show."""

from __future__ import annotations

from typing import IO, Any

from hnr_taichi import checks

__all__ = ["DecisionProgress", "end_reason"]


def end_reason(steps: list[Any], budget: int) -> str:
    """Why an episode's decisions ended: the policy's STOP, the decision budget spent, or the
    environment ending the episode (its action limit)."""
    if steps and steps[-1].action == "stop":
        return "the policy stopped"
    if len(steps) >= budget:
        return "decision budget spent"
    return "the episode ended (action limit)"


class DecisionProgress:
    """A tqdm bar over one episode's decisions.

    Its total is the episode's decision budget while it runs (``3/15``); at the end it closes at
    the number of decisions really taken, as a full bar (``6/6``), with why it ended and the
    budget (``the policy stopped, budget 15``).

    Args:
        budget: the decision budget (`AgentConfig.max_decisions`).
        enabled: False: every call does nothing (``--quiet``).
        file: where the bar goes (default stderr).
    """

    def __init__(self, budget: int, enabled: bool = True, file: IO[str] | None = None) -> None:
        budget = checks.integer("budget", budget, minimum=1, wrong_type=ValueError)
        self.budget = budget
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(
                total=budget, desc="decisions", unit="decision", file=file, dynamic_ncols=True
            )

    def update(self, decision: int, n_active: int = 1, actions: int | None = None) -> None:
        """After decision number ``decision`` (1-based); the agent's ``progress`` callback."""
        if self.bar is None:
            return
        self.bar.n = min(decision, self.budget)
        if actions is not None:
            self.bar.set_postfix_str(f"{actions} actions", refresh=False)
        self.bar.refresh()

    def close(self, n_decisions: int, reason: str = "") -> None:
        """End the bar at ``n_decisions`` decisions (its total becomes that count)."""
        if self.bar is None:
            return
        self.bar.total = max(1, n_decisions)
        self.bar.n = n_decisions
        self.bar.set_postfix_str(
            f"{reason}, budget {self.budget}" if reason else f"budget {self.budget}",
            refresh=False,
        )
        self.bar.close()  # draws the final state
        self.bar = None
