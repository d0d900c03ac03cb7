"""The policy interface and the runner that serves the policy channel.

A policy maps an observation of the follower (and, for learned policies, camera images) to joint
targets. The runner queries it at ``policy_hz``; a policy whose ``act`` blocks (torch inference)
declares ``blocking = True`` and is called in a worker thread, never on the event loop. Policies are
chosen by name through a lazy registry, so the core never imports torch.
"""

from __future__ import annotations

import abc
import asyncio
import importlib
import os
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from copilot.clock import MONOTONIC, Clock
from copilot.errors import ConfigError, PolicyError
from copilot.messages import FollowerCommand, FollowerState, Source, vec

__all__ = ["Observation", "PolicyOutput", "Policy", "POLICIES", "make_policy", "policy_from_config", "PolicyRunner"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Observation:
    """What a policy sees.

    Attributes:
        t_ns: time of the follower sample [ns].
        q: (n,) follower joint positions [rad].
        dq: (n,) follower joint velocities [rad/s].
        gripper: gripper state, 0 open .. 1 closed [-].
        images: camera name -> (H, W, 3) uint8 image, when cameras are attached.
        extra: (k,) task state for state-only policies in simulation (object poses), or empty.
    """

    t_ns: int
    q: FloatArray
    dq: FloatArray
    gripper: float = 0.0
    images: dict[str, NDArray[np.uint8]] = field(default_factory=dict)
    extra: FloatArray = field(default_factory=lambda: vec(np.zeros(0)))

    @staticmethod
    def of(state: FollowerState) -> Observation:
        """The observation of a follower state alone."""
        return Observation(state.t_ns, state.q, state.dq, state.gripper)


@dataclass(frozen=True, slots=True)
class PolicyOutput:
    """A policy's action.

    Attributes:
        q: (n,) follower joint targets [rad].
        gripper: gripper command, 0 open .. 1 closed [-].
    """

    q: FloatArray
    gripper: float


class Policy(abc.ABC):
    """A follower policy.

    Attributes:
        name: short label ("replay", "act").
        version: identifies the weights in use (changes on a hot swap).
        blocking: True when ``act`` may take long (inference): the runner then calls it in a thread.
        fine_tunable: True when the policy can take new weights while it serves
            (:meth:`swap_weights`): the live fine-tuner refuses the others, saying why.
    """

    name: str = "policy"
    version: str = "0"
    blocking: bool = False
    fine_tunable: bool = False

    @abc.abstractmethod
    def act(self, obs: Observation) -> PolicyOutput:
        """The action for this observation."""

    async def act_lockstep(self, obs: Observation) -> PolicyOutput:
        """:meth:`act` in a lockstep run, where simulated time waits for the answer: a policy
        whose model is shared by rollouts run side by side awaits the others' queries here, to
        answer them in one model run. By default, :meth:`act`."""
        return self.act(obs)

    def reset(self, obs: Observation) -> None:
        """Called when the policy takes control (the arbiter switches to POLICY)."""

    def observe(self, cmd: FollowerCommand) -> None:
        """Sees every command forwarded to the follower (a replay policy records human segments)."""

    def background(self, bus: Any, cfg: Any) -> list[Coroutine[Any, Any, None]]:
        """Coroutines the controller runs beside its loops while this policy serves (a learned
        policy's live fine-tuner, watching the bus for its trigger). None by default."""
        return []

    def attach(self, bus: Any = None, *, extra: Callable[[], FloatArray] | None = None) -> None:
        """Take what an observation needs and the controller's do not carry: camera frames from
        ``bus.camera``, the task state from ``extra``. A policy that needs neither ignores both."""

    def close(self) -> None:
        """Release what the policy holds (an inference process, a fine-tune worker); a no-op by
        default. Safe to call twice."""

    def swap_weights(self, checkpoint: str | os.PathLike[str]) -> str:
        """Stage new weights (a fine-tune's checkpoint) to take over at the next chance; returns
        their version. Only a :attr:`fine_tunable` policy can."""
        raise PolicyError(f"the policy {self.name!r} cannot take new weights (it is not fine-tunable)")


# name -> (module, class); imported only when chosen.
POLICIES: dict[str, tuple[str, str]] = {
    "replay": ("policy.replay", "ReplayPolicy"),
    "act": ("policy.runner", "ActPolicy"),
}


def make_policy(kind: str, **kwargs: Any) -> Policy:
    """Build a policy by registry name."""
    if kind not in POLICIES:
        raise ConfigError(f"unknown policy {kind!r}; known: {', '.join(POLICIES)}")
    module, cls = POLICIES[kind]
    factory: Callable[..., Policy] = getattr(importlib.import_module(module), cls)
    return factory(**kwargs)


def policy_from_config(cfg: Any) -> Policy:
    """Build the policy a ``[policy]`` section names, with all of that section's settings.

    A policy class with a ``from_config`` classmethod reads the section itself (ACT: checkpoint,
    ensembling, inference process); others are built with no arguments.
    """
    if cfg.kind not in POLICIES:
        raise ConfigError(f"unknown policy {cfg.kind!r}; known: {', '.join(POLICIES)}")
    module, cls = POLICIES[cfg.kind]
    klass = getattr(importlib.import_module(module), cls)
    from_config = getattr(klass, "from_config", None)
    return cast(Policy, from_config(cfg) if from_config is not None else klass())


class PolicyRunner:
    """Serves the policy channel: queries the policy and publishes its command.

    Args:
        policy: the policy in use (``swap`` replaces it between two queries).
        publish: called with each FollowerCommand(source=POLICY).
    """

    def __init__(self, policy: Policy, publish: Callable[[FollowerCommand], None], clock: Clock = MONOTONIC) -> None:
        self.clock = clock
        self.policy = policy
        self._publish = publish
        self.queries = 0
        self.errors = 0
        self.last_error = ""

    def swap(self, policy: Policy) -> None:
        """Use ``policy`` from the next query on (the control loop never waits for this)."""
        self.policy = policy

    async def query(self, state: FollowerState, *, inline: bool = False) -> FollowerCommand | None:
        """Run the policy once on ``state``; returns the published command (None on failure).

        A blocking policy runs on a worker thread so that the loop goes on meanwhile; ``inline``
        runs it in the caller (a lockstep run in simulated time, where nothing else waits and a
        thread hand-off per query would only cost time: the results are the same).
        """
        obs = Observation.of(state)
        policy = self.policy
        try:
            if inline:
                out = await policy.act_lockstep(obs)
            else:
                out = await asyncio.to_thread(policy.act, obs) if policy.blocking else policy.act(obs)
        except Exception as err:  # noqa: BLE001 - a failing policy must not take the controller down
            self.errors += 1
            self.last_error = f"{type(err).__name__}: {err}"
            return None
        self.queries += 1
        cmd = FollowerCommand(self.clock.now_ns(), vec(out.q), float(out.gripper), Source.POLICY)
        self._publish(cmd)
        return cmd
