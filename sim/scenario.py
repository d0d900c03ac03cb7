"""The scripted scenario of ``copilot run`` on the simulated setup: every mode, switch and alpha change.

Teleop along a trajectory, an alpha change from 2.0 to 0.5 in mid-motion, a hand-back to POLICY, a
takeover back to TELEOP, a stop (HOLD) and a resume. The scripted hand
(:class:`sim.leader.ScriptedHand`) lets go of the handle before a hand-back and takes it again
with the takeover, as a person would. A run on real devices has no scenario: its operator is a
person (:mod:`copilot.app.commands`).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from copilot.controller import Controller
from copilot.messages import OperatorAction
from sim.leader import ScriptedHand

__all__ = ["Step", "scenario_steps", "play", "REFUSAL_WAIT_S", "RESUME_RETRY_S"]


Step = tuple[float, str, Callable[[Controller, ScriptedHand], None]]
"""When [s after the first tick], what (as printed), and the action on the controller and the hand."""


def scenario_steps(duration_s: float, *, record: bool = False) -> list[Step]:
    """The scripted run, with times scaled to ``duration_s`` (designed for 10 s).

    With ``record``, a demo is recorded from the first resume to the hand-back (the takeover's
    clip is the recorder's own doing).
    """
    k = duration_s / 10.0

    def op(action: OperatorAction, value: float | None = None) -> Callable[[Controller, ScriptedHand], None]:
        return lambda c, h: c.send(action, value, origin="scenario")

    def hand(engaged: bool, action: OperatorAction) -> Callable[[Controller, ScriptedHand], None]:
        def f(c: Controller, h: ScriptedHand) -> None:
            h.engage(engaged)
            c.send(action, origin="scenario")

        return f

    steps = [
        (0.05 * k, "resume into TELEOP", op(OperatorAction.RESUME)),
        (2.5 * k, "alpha 2.0 -> 0.5 in mid-motion", op(OperatorAction.SET_ALPHA, 0.5)),
        (4.0 * k, "hand back to POLICY", hand(False, OperatorAction.HAND_BACK)),
        (6.0 * k, "take over to TELEOP", hand(True, OperatorAction.TAKE_OVER)),
        (7.5 * k, "stop (HOLD)", op(OperatorAction.HOLD)),
        (8.5 * k, "resume", op(OperatorAction.RESUME)),
    ]
    if record:
        steps.insert(1, (0.05 * k, "start recording a demo", op(OperatorAction.RECORD_START)))
        steps.insert(4, (4.0 * k, "stop the demo", op(OperatorAction.RECORD_STOP)))
    return steps


REFUSAL_WAIT_S = 0.5  # longest wait for the controller to apply a step before printing it [s]
RESUME_RETRY_S = 2.0  # a resume refused for a passing reason (stale data at start-up) is tried again this long [s]
RESUME_RETRY_EVERY_S = 0.05  # [s]


async def play(controller: Controller, hand: ScriptedHand, steps: list[Step], log: Callable[[str], None]) -> None:
    """Play ``steps``; each is printed once the controller has applied it, as done or as refused
    with the controller's reason (a fault from the operator's side, e.g. a take-over in HOLD).

    A refused resume is tried again for up to ``RESUME_RETRY_S``, as a person would press the key
    again (each refusal is printed): on a loaded machine the devices' first states can be stale.
    """
    loop = asyncio.get_running_loop()
    c = controller
    # The scenario's clock starts with the controller's first tick, as the run's duration does:
    # connecting the devices can take a while on a loaded machine.
    await c.ticking()

    async def apply(action: Callable[[Controller, ScriptedHand], None]) -> list[str]:
        return await c.applied(lambda: action(c, hand), REFUSAL_WAIT_S)

    t0 = loop.time()
    for t, label, action in steps:
        await asyncio.sleep(max(0.0, t0 + t - loop.time()))
        refused = await apply(action)
        give_up = loop.time() + RESUME_RETRY_S
        while (
            refused and all(r.startswith("cannot resume") for r in refused) and loop.time() < give_up and not c.stopping.is_set()
        ):
            log(f"[{t:6.2f} s] {label}: refused: {'; '.join(refused)}; trying again")
            await asyncio.sleep(RESUME_RETRY_EVERY_S)
            refused = await apply(action)
        log(f"[{t:6.2f} s] {label}" + (f": refused: {'; '.join(refused)}" if refused else ""))
